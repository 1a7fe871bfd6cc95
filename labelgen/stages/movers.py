"""The dynamic mask (paper Sec. III-A): the points of a frame that do not move rigidly.

:func:`moving_mask` joins the geometric check (labelgen.stages.consistency) with the photometric
check of the rigid flow at the label scale, groups masked pixels into depth-continuous regions and
dilates the result. The geometric check misses a car whose surface slides along itself (the side of
an oncoming car: the rigidly moved point lands on the same plane) and far movers whose motion hides
in the stereo noise; their texture still moves, so the image of the other frame, sampled where the
rigid flow points, no longer matches. All functions work on the flow stage's grid (every stride-th
input pixel, (h, w)); measured choices in bench/label_accuracy.py.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import cv2
import numpy as np

from labelgen.core.geometry import inv_T, pixel_grid
from labelgen.stages.consistency import Consistency, nearer_split, occluder_pixels, rigid_consistency

if TYPE_CHECKING:
    from labelgen.stages.flow import FlowConfig, GridFrame


def grid_image(image: np.ndarray, stride: int, blur_px: float) -> np.ndarray:
    """(h, w) float32 grey image on the grid of every stride-th pixel, blurred first by a Gaussian of
    blur_px grid pixels (the label scale: texture finer than a label pixel does not decide).
    image: (H, W) or (H, W, 3) RGB uint8."""
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    out = grey.astype(np.float32)
    if blur_px > 0:
        out = cv2.GaussianBlur(out, (0, 0), blur_px * stride)
    return np.ascontiguousarray(out[::stride, ::stride])


def warp_zncc(image_a: np.ndarray, image_b: np.ndarray, flow: np.ndarray, window: int) -> tuple:
    """Zero-mean normalised cross-correlation of each window x window neighbourhood of image_a with
    image_b sampled at pixel + flow: ((h, w) float32 in [-1, 1], NaN where the warped window leaves b;
    (h, w) float32 grey-level variance of a's window). image_a, image_b: (h, w) float32; flow: (h, w, 2)
    grid px from a to b, NaN where undefined."""
    return window_zncc(image_a, warp(image_b, flow), window)


def warp(image_b: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """(h, w) float32: image_b (h, w) float32 sampled at pixel + flow (h, w, 2) grid px (bilinear), NaN
    where the sample leaves b or the flow is undefined (NaN)."""
    # one (h, w, 2) map: OpenCV samples it as the two planes (the same positions), numpy skips the strided planes
    maps = np.nan_to_num(flow, nan=-1e6).astype(np.float32, copy=False) + pixel_grid(*image_b.shape)
    warped = cv2.remap(image_b, maps, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)
    inside = cv2.remap(np.ones_like(image_b), maps, None, cv2.INTER_LINEAR, borderValue=0.0) > 0.999
    return np.where(inside, warped, np.float32(np.nan))


def window_zncc(image_a: np.ndarray, warped: np.ndarray, window: int, stats_a: tuple | None = None) -> tuple:
    """(zncc, var) of warp_zncc from image_a and the warped image_b (warp), both (h, w) float32.
    stats_a: window_stats(image_a, window), when the caller has them already (a frame a is compared with
    up to two frames b)."""
    inside = np.isfinite(warped)
    b = np.where(inside, warped, np.float32(0))
    ma, var_a = window_stats(image_a, window) if stats_a is None else stats_a
    mb = _window_mean(b, window)
    var_b = _window_mean(b * b, window) - mb**2
    zncc = (_window_mean(image_a * b, window) - ma * mb) / np.sqrt(np.maximum(var_a * var_b, 1e-6))
    return np.where(_window_mean(inside.astype(np.float32), window) > 0.999, zncc, np.nan), var_a


def window_stats(image: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    """(mean, variance) (h, w) float32 of the grey levels of image (h, w) float32 in each window x window
    neighbourhood, as window_zncc takes them."""
    mean = _window_mean(image, window)
    return mean, _window_mean(image * image, window) - mean**2


def _window_mean(x: np.ndarray, window: int) -> np.ndarray:
    return cv2.boxFilter(x, -1, (window, window), borderType=cv2.BORDER_REFLECT)


class SameDepthWindows:
    """The photometric check's windows of frame a cut to the centre pixel's depth, where they straddle
    a depth step (a pixel of the window nearer or farther than the centre by more than step * depth +
    2 cm, or one without depth).

    A static pixel beside a mover correlates badly over its whole window, since the mover's part of it
    moved; over its part at its own depth (within step * depth + 2 cm) it correlates well, while a
    mover's pixel stays low there too, as its own surface moved. image_a: (h, w) float32 grid image;
    depth: (h, w) m, inf or NaN invalid. Made once per frame a and used against each other frame."""

    def __init__(self, image_a: np.ndarray, depth: np.ndarray, window: int, step: float):
        self.window, self.r = window, window // 2
        z = np.where(np.isfinite(depth), depth, np.float32(0)).astype(np.float32)  # 0: matches no centre
        square = np.ones((window, window), np.uint8)
        far, near = cv2.dilate(z, square), cv2.erode(z, square)  # border: replicated (OpenCV's default)
        self.across = (far > z * (1 + step) + 0.02) | (near < z * (1 - step) - 0.02)
        self.z, self.step = z, np.float32(step)
        self.width = depth.shape[1] + 2 * self.r
        dv, du = np.mgrid[0:window, 0:window]
        self.offsets = (dv * self.width + du).ravel()  # a window's pixels from its top-left corner, padded
        self.pad_z, self.pad_a = self._pad(z), self._pad(image_a)

    def _pad(self, x: np.ndarray) -> np.ndarray:
        r = self.r  # (OpenCV pads in half numpy's time)
        return cv2.copyMakeBorder(x.astype(np.float32), r, r, r, r, cv2.BORDER_CONSTANT, value=0).ravel()

    def clear(self, flagged: np.ndarray, warped: np.ndarray, min_zncc: float, min_share: float, min_var: float):
        """flagged (h, w) bool without the windows across a step whose part at the centre's depth, if at
        least min_share of the window and with a grey-level variance of at least min_var, correlates at
        least min_zncc with warped (h, w) float32 (frame b sampled at pixel + rigid flow, warp)."""
        v, u = np.divmod(np.flatnonzero(flagged & self.across), flagged.shape[1])  # (np.nonzero: 3x the time)
        if len(v) == 0:
            return flagged
        index = (v * self.width + u)[:, None] + self.offsets[None]  # (N, window^2) in the padded grids
        z0 = self.z[v, u][:, None]
        same = np.abs(np.take(self.pad_z, index) - z0) <= z0 * self.step + np.float32(0.02)  # padding: 0 m
        n = np.count_nonzero(same, axis=1).astype(np.float32)
        a = np.take(self.pad_a, index)
        a *= same
        b = np.nan_to_num(np.take(self._pad(warped), index))  # NaN to 0 on the windows' pixels only
        b *= same
        with np.errstate(invalid="ignore", divide="ignore"):
            ma, mb = a.sum(axis=1) / n, b.sum(axis=1) / n
            va = np.einsum("ij,ij->i", a, a) / n - ma**2
            vb = np.einsum("ij,ij->i", b, b) / n - mb**2
            zncc = (np.einsum("ij,ij->i", a, b) / n - ma * mb) / np.sqrt(np.maximum(va * vb, 1e-6))
        cleared = (n >= min_share * self.window**2) & (va >= min_var) & (zncc >= min_zncc)
        out = flagged.copy()
        out[v[cleared], u[cleared]] = False
        return out


def photometric_mask(zncc: np.ndarray, var: np.ndarray, min_zncc: float, min_var: float, open_px: int) -> np.ndarray:
    """(h, w) bool: textured pixels (window variance var >= min_var) whose neighbourhood, moved by the
    rigid flow, correlates below min_zncc (zncc, var from warp_zncc); specks removed by an opening of
    radius open_px. Pixels that cannot be checked (zncc NaN) are False."""
    with np.errstate(invalid="ignore"):
        mask = (zncc < min_zncc) & (var >= min_var)
    return opening(mask, open_px)


def opening(mask: np.ndarray, radius: int) -> np.ndarray:
    """Morphological opening with a disc of the radius (px); 0 leaves the mask as it is."""
    if radius <= 0:
        return mask
    return cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_OPEN, _disc(radius)).astype(bool)


def dilate(mask: np.ndarray, radius: int) -> np.ndarray:
    """Dilation with a disc of the radius (px); 0 leaves the mask as it is."""
    if radius <= 0:
        return mask
    return cv2.dilate(mask.astype(np.uint8), _disc(radius)).astype(bool)


def dilate_behind(mask: np.ndarray, depth: np.ndarray, radius: int, step: float) -> np.ndarray:
    """mask plus the pixels within radius (px) of it that lie behind it: farther than the nearest masked
    depth around them by more than step * depth, or without depth (the background along a mover's
    outline, where label pixels straddle both); 0 leaves the mask as it is. depth: (h, w) m, inf or NaN
    invalid."""
    if radius <= 0 or not mask.any():
        return mask
    z = np.where(np.isfinite(depth), depth, np.inf).astype(np.float32)
    near = cv2.erode(np.where(mask, z, np.float32(np.inf)), _disc(radius), borderType=cv2.BORDER_REPLICATE)
    return mask | (np.isfinite(near) & (z > near * (1 + step)))


def dilate_along(mask: np.ndarray, depth: np.ndarray, radius: int, step: float, min_px: int = 0) -> np.ndarray:
    """mask plus the pixels within radius (px) of its parts of at least min_px pixels (8-connected; 0:
    of every part) that are not behind it: no farther than the farthest masked depth around them by more
    than step * depth. Those are a mover's own edge strips and side faces, which the checks pass and
    the depth steps cut from its regions; specks of the mask on the static scene do not grow. 0 leaves
    the mask as it is. depth: (h, w) m, inf or NaN invalid (such pixels are not taken)."""
    if radius <= 0 or not mask.any():
        return mask
    z = np.where(np.isfinite(depth), depth, np.inf).astype(np.float32)
    seed = large_parts(mask, min_px)
    far = cv2.dilate(np.where(seed & np.isfinite(z), z, np.float32(0)), _disc(radius), borderType=cv2.BORDER_REPLICATE)
    return mask | ((far > 0) & np.isfinite(z) & (z <= far * (1 + step)))


def large_parts(mask: np.ndarray, min_px: int) -> np.ndarray:
    """The parts of mask (8-connected) of at least min_px pixels; min_px <= 1 keeps them all."""
    if min_px <= 1:
        return mask
    _, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    big = np.bincount(labels.ravel()) >= min_px  # (WithStats costs three times as much)
    big[0] = False
    return np.take(big, labels)  # (take: half the time of big[labels])


def _disc(radius: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


def depth_regions(depth: np.ndarray, step: float, within: np.ndarray) -> np.ndarray:
    """(h, w) int32 labels of depth-continuous regions inside `within` (0: outside, no depth or on a
    depth step).

    depth: (h, w) m, inf or NaN invalid; within: (h, w) bool. A pixel lies on a step when its right or
    lower neighbour differs by more than step * depth + 2 cm; the remaining pixels are joined 4-connected.
    """
    z = np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)
    cut = np.zeros(z.shape, bool)
    cut[:, 1:] |= np.abs(np.diff(z, axis=1)) > step * np.minimum(z[:, 1:], z[:, :-1]) + 0.02
    cut[1:] |= np.abs(np.diff(z, axis=0)) > step * np.minimum(z[1:], z[:-1]) + 0.02
    _, labels = cv2.connectedComponents(((z > 0) & ~cut & within).astype(np.uint8), connectivity=4)
    return labels


def grow_to_regions(mask: np.ndarray, labels: np.ndarray, share: float, reach_px: int = 0) -> np.ndarray:
    """mask (h, w) bool plus every region of labels (from depth_regions) of which at least share is
    masked, so that a partly detected object is masked whole; share > 1 leaves the mask as it is.
    reach_px > 0: only the region's pixels within reach_px of the mask (in x and in y) are taken (a
    mover's region runs on into the road it stands on; the part of the mover the checks missed lies
    near the part they caught)."""
    if share > 1:
        return mask
    total = np.bincount(labels.ravel())
    hit = np.bincount(labels.ravel(), weights=mask.ravel().astype(np.float64), minlength=len(total))
    whole = hit >= share * np.maximum(total, 1)
    whole[0] = False
    grown = np.take(whole, labels)
    if reach_px > 0 and grown.any():
        square = np.ones((2 * reach_px + 1, 2 * reach_px + 1), np.uint8)  # separable: cheaper than a disc
        grown &= cv2.dilate(mask.astype(np.uint8), square).astype(bool)
    return mask | grown


def fill_holes(mask: np.ndarray) -> np.ndarray:
    """mask (h, w) bool plus every unmasked 4-connected patch that it encloses (one not touching the
    image border): the untextured inside of a mover that no check could see."""
    n, labels = cv2.connectedComponents((~mask).astype(np.uint8), connectivity=4)
    border = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    enclosed = np.ones(n, bool)
    enclosed[border] = False
    enclosed[0] = False  # label 0 is the mask itself
    return mask | np.take(enclosed, labels)


# --- the moving mask of one frame ----------------------------------------------------------------


def dynamic_mask(
    forward: Consistency, backward: Consistency, cfg: FlowConfig, split: tuple[np.ndarray, np.ndarray] | None = None
) -> np.ndarray:
    """(h, w) bool over frame t-1: points that do not move rigidly, thin strips removed by opening.

    forward compares t-1 with t, backward t with t-1. A point of t-1 is dynamic when its
    score exceeds cfg.dynamic_sigmas, except when frame t measures something nearer there
    that is itself static (its own backward score is low): then the point is merely occluded.
    split: nearer_split(forward, backward, cfg), when the caller has it already.
    """
    occluded = (split or nearer_split(forward, backward, cfg))[0]
    mask = np.isfinite(forward.score) & (forward.score > cfg.dynamic_sigmas) & ~occluded
    return opening(mask, cfg.open_px)


def grid_grey(image: np.ndarray, cfg: FlowConfig) -> np.ndarray | None:
    """(h, w) float32: the image on the flow grid as the photometric check compares it (None when the
    check is off, photo_min_zncc <= -1)."""
    return grid_image(image, cfg.stride, cfg.photo_blur_px) if cfg.photo_min_zncc > -1 else None


def _grey_of(frame: GridFrame, cfg: FlowConfig) -> np.ndarray | None:
    """The frame's grid image: the one it carries, else made here (grid_grey)."""
    if frame.grey is None:
        return grid_grey(frame.image, cfg)
    if frame.grey.shape != frame.points.shape[:2]:
        raise ValueError(
            f"the frame's grid image is {frame.grey.shape}, its points {frame.points.shape[:2]}: "
            "made with another stride"
        )
    return frame.grey


def rigid_match_share(
    a: GridFrame, depth_a: np.ndarray, b: GridFrame, T_b_a: np.ndarray, K: np.ndarray, baseline: float, cfg
) -> float | None:
    """How much of the image motion a pose explains: the share of frame a's textured points (depth_a
    (h, w) m below cfg.max_depth, grey-level variance at least cfg.photo_min_var, seen by frame b) whose
    window still correlates at cfg.photo_min_zncc or better where the pose moves them into b (their
    rigid flow). T_b_a: (4, 4) maps a's camera coordinates into b's; K: (3, 3) of the grid. A right pose
    scores near 1 (less the movers and what the motion hides); a pose off by a whole step moves the
    points to where b sees something else and scores low. None when the photometric check is off
    (cfg.photo_min_zncc <= -1) or no point can be checked."""
    grey_a, grey_b = _grey_of(a, cfg), _grey_of(b, cfg)
    if grey_a is None or grey_b is None:
        return None
    forward = rigid_consistency(a.points, T_b_a, b.points32, K, baseline, cfg)
    zncc, var = warp_zncc(grey_a, grey_b, forward.flow, cfg.photo_window)
    checked = np.isfinite(forward.score) & (depth_a < cfg.max_depth) & np.isfinite(zncc) & (var >= cfg.photo_min_var)
    n = int(checked.sum())
    return float(np.count_nonzero(zncc[checked] >= cfg.photo_min_zncc) / n) if n else None


def moving_mask(
    a: GridFrame,
    others: list[tuple[GridFrame, np.ndarray]],
    depth_a: np.ndarray,
    K: np.ndarray,
    baseline: float,
    cfg,
    forwards: list[Consistency] | None = None,
) -> np.ndarray:
    """(h, w) bool over frame a: pixels whose points do not move rigidly into any of the other frames.

    others: (frame b, T_b_a (4, 4) mapping a's camera coordinates into b's); K: (3, 3) of the grid.
    Per frame b: the geometric check (dynamic_mask) and the photometric check of the rigid flow
    (photometric_mask; where the geometric check passes a pixel, a window across a
    depth step is judged by its part at the centre's depth, SameDepthWindows), where a point hidden
    by a mover in b (hidden_by_mover) counts only if no other frame sees it static (after the regions,
    unless cfg.hidden_seeds_regions); then
    depth-continuous regions near the mask's parts of at least cfg.group_min_px (depth_a: (h, w) m), the
    movers' own edges, what lies behind the outline and the dilation, the last two of the mask's parts of at
    least cfg.grow_min_px only (FlowConfig).
    forwards: rigid_consistency of a against each of the others, when the caller has them already
    (default: computed here).
    """
    shape = depth_a.shape
    mask = np.zeros(shape, bool)  # seen moving in some frame
    hidden = np.zeros(shape, bool)  # hidden by a mover in some frame
    confirmed = np.zeros(shape, bool)  # seen static in some frame, by both checks
    weak = np.zeros(shape, bool)  # weaker evidence, or no texture to check: where a group may grow
    unchecked = np.ones(shape, bool)  # no frame could check it (its rigid motion leaves every other image)
    image_a = _grey_of(a, cfg)
    same_depth = None
    if cfg.photo_min_zncc > -1 and cfg.photo_depth_share <= 1:
        same_depth = SameDepthWindows(image_a, depth_a, cfg.photo_window, cfg.group_depth_step)
    photo_args = (cfg.photo_min_zncc, cfg.photo_depth_share, cfg.photo_min_var)
    stats_a = window_stats(image_a, cfg.photo_window) if cfg.photo_min_zncc > -1 else None
    for k, (b, T_b_a) in enumerate(others):
        forward = forwards[k] if forwards else rigid_consistency(a.points, T_b_a, b.points32, K, baseline, cfg)
        T_a_b = inv_T(T_b_a)
        backward = rigid_consistency(b.points, T_a_b, a.points32, K, baseline, cfg, only=occluder_pixels(forward))
        split = nearer_split(forward, backward, cfg)
        geo = dynamic_mask(forward, backward, cfg, split)
        hid = split[1] if cfg.confirm_hidden else np.zeros(shape, bool)  # hidden_by_mover
        hidden |= hid
        mask |= geo & ~hid
        seen_static = np.isfinite(forward.score) & (forward.score <= cfg.dynamic_sigmas)
        unchecked &= ~np.isfinite(forward.score)
        near_hid = dilate(hid, cfg.hidden_photo_px)  # evidence there says only that a mover hides it
        weak |= np.isfinite(forward.score) & (forward.score > cfg.group_sigmas) & ~hid
        if cfg.photo_min_zncc > -1:
            image_b = _grey_of(b, cfg)
            warped = warp(image_b, forward.flow)
            zncc, var = window_zncc(image_a, warped, cfg.photo_window, stats_a)
            raw = photometric_mask(zncc, var, cfg.photo_min_zncc, cfg.photo_min_var, 0)
            # a static pixel beside a mover: judged by its window's part at its own depth
            flagged = raw if same_depth is None else (raw & geo) | same_depth.clear(raw & ~geo, warped, *photo_args)
            photo = opening(flagged, cfg.photo_open_px) & np.isfinite(a.points[..., 2])
            mask |= photo & ~near_hid
            seen_static &= ~photo
            unchecked &= np.isnan(zncc)
            with np.errstate(invalid="ignore"):
                low = (zncc < cfg.group_zncc) & ~(raw & ~flagged)  # a cleared pixel is no weak evidence
                weak |= (low & ~near_hid) | (var < cfg.photo_min_var)
        confirmed |= seen_static
    unvouched = hidden & ~confirmed  # hidden wherever it was not seen static: no frame vouches for it
    if cfg.hidden_seeds_regions:
        mask |= unvouched
    if cfg.group_unchecked:
        weak |= unchecked
    regions = depth_regions(depth_a, cfg.group_depth_step, within=mask | weak)
    seeds = large_parts(mask, cfg.group_min_px)  # specks of stereo noise take no region
    mask = grow_to_regions(seeds, regions, cfg.group_share, cfg.group_reach_px) | mask | unvouched
    if cfg.fill_holes:
        mask = fill_holes(mask)
    mask = dilate_along(mask, depth_a, cfg.along_px, cfg.group_depth_step, cfg.along_min_px)
    grows = large_parts(mask, cfg.grow_min_px)  # specks on the static scene do not grow
    grown = dilate_behind(grows, depth_a, cfg.behind_px, cfg.group_depth_step)
    return dilate(grown, cfg.dilate_px) | mask
