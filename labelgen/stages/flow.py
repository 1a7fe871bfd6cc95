"""3D flow, the dynamic mask and the projected 2D flow (paper Sec. III-A, eqs. 6-7).

All functions are pure numpy. Frames: ``prev`` is frame t-1, ``cur`` frame t;
``T_prev_cur`` (4, 4) maps current-camera coordinates into the previous
camera (the Stereo-se3 of the pair). Pixel centres are integer coordinates.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from labelgen.core.geometry import inv_T, linear, pixel_grid, transform_points
from labelgen.stages import movers
from labelgen.stages.depth import pixel_rays


@dataclass(frozen=True)
class FlowConfig:
    """Training resolution, the depth range that yields flow labels, and the dynamic-mask rule.

    A pixel is dynamic when its point, moved by the rigid motion, lies more
    than ``dynamic_sigmas`` standard deviations from frame t's surface at its
    projection (and is not merely occluded by a static point, see
    :func:`dynamic_mask`), or when its neighbourhood, moved by the rigid flow,
    does not match frame t's image (``photo_*``, labelgen.stages.movers; a
    window across a depth step is judged by its part at the centre's depth,
    ``photo_depth_share``, so that the static scene beside a mover is not
    flagged for the mover's part of its window); with
    ``three_frames`` both checks also run against frame t-2. A point that a
    mover hides in one frame (:func:`hidden_by_mover`) is dynamic only when no
    other frame sees it static (``confirm_hidden``; the photometric check does
    not count within ``hidden_photo_px`` of it): the scene a large mover
    uncovers stays labelled. Masked pixels then take along the depth-continuous
    region of weaker evidence (or of pixels no frame can check,
    ``group_unchecked``) around them, within ``group_reach_px`` of them, so
    that a partly detected car is masked whole (``group_*``; only the mask's
    parts of at least ``group_min_px`` take regions); the hidden points
    that no frame vouches for join only then (``hidden_seeds_regions``: they
    seed no region), holes in the mask are filled, the mask's large parts grow
    ``along_px`` over what is not behind them (a mover's own edge strips, which
    pass the checks), then grow ``behind_px`` over what lies behind their
    outline (label pixels there straddle the mover) and are dilated by
    ``dilate_px``; parts smaller than ``grow_min_px``, mostly specks of stereo
    noise on the static scene, do not grow. Measured on the
    benchmark's 60-frame sequences (README, moving objects): contamination
    0.09 / 0.09 % of valid label pixels on the KITTI-like / EuRoC-like ones,
    0.30 / 0.18 % with the hard movers (street / room); static coverage at
    least 95 % of the geometric check's alone on all four (the hard street
    98.9 %), and on the 300-frame ones too (the hard street 95.6 %). The
    stereo uncertainty is anisotropic: along the viewing ray
    sigma = z^2 sigma_d / (f b) (disparity error ``disparity_sigma_px``),
    across it sigma = z sigma_px / f (``pixel_sigma_px``), each plus
    ``sigma_floor_m``. Defaults chosen by
    bench/label_accuracy.py.
    """

    width: int = 640
    height: int = 192
    max_depth: float = 80.0  # m, pixels further away give no flow label
    dynamic_sigmas: float = 3.0
    disparity_sigma_px: float = 0.3
    pixel_sigma_px: float = 0.3
    sigma_floor_m: float = 0.01
    stride: int = 2  # the flow stage works on every stride-th pixel (labels are at ~half resolution)
    open_px: int = 2  # morphological opening radius that removes thin occlusion strips, px
    three_frames: bool = True  # also check frame t-1 against t-2 (movers leaving the image towards t)
    photo_min_zncc: float = 0.7  # photometric check: dynamic below this correlation (-1: no check)
    photo_blur_px: float = 0.5  # Gaussian blur before it, grid px (about the label scale)
    photo_window: int = 9  # its correlation window, grid px
    photo_min_var: float = 4.0  # windows with less grey-level variance are not checked
    photo_open_px: int = 2  # opening radius of the photometric mask, grid px (was 1)
    photo_depth_share: float = 0.2  # a window across a depth step: its part at the centre's depth (> 1: off)
    group_share: float = 0.5  # a depth-continuous region this much masked is masked whole (> 1: off)
    group_depth_step: float = 0.05  # relative depth step that separates regions
    group_sigmas: float = 1.5  # regions grow only over pixels with this much geometric residual,
    group_zncc: float = 0.9  # or correlating below this, or too untextured to check
    group_reach_px: int = 15  # a region is taken only this near the masked pixels (0: whole, as before), grid px
    group_min_px: int = 300  # only the mask's parts at least this large take regions (0: all, as before), grid px
    confirm_hidden: bool = True  # a point a mover hides in one frame is dynamic only if no other frame sees it static
    hidden_photo_px: int = 6  # nor does the photometric check count this close to where a mover hides it, grid px
    hidden_seeds_regions: bool = False  # such unvouched hidden points join the mask after the regions (True: before)
    group_unchecked: bool = True  # regions also grow over pixels that no other frame can check
    fill_holes: bool = True  # mask what the mask encloses (the untextured inside of a mover)
    dilate_px: int = 1  # final dilation of the dynamic mask, grid px
    along_px: int = 2  # before it, the mask grows this far over what is not behind it (a mover's edges; was 0)
    along_min_px: int = 1000  # from the parts of the mask at least this large only (0: all), grid px
    behind_px: int = 2  # then this far over what lies behind it (a mover's outline; was 4), grid px
    grow_min_px: int = 300  # behind_px and dilate_px grow only the mask's parts at least this large (0: all), grid px

    def problems(self) -> list[str]:
        """What is wrong with this config (empty list: nothing)."""
        out = []
        if self.width < 16 or self.height < 16:
            out.append(f"flow.width/height: expected at least 16x16, found {self.width}x{self.height}")
        sigmas = (self.disparity_sigma_px, self.pixel_sigma_px, self.sigma_floor_m)
        if not self.max_depth > 0 or not self.dynamic_sigmas > 0 or min(sigmas) < 0:
            out.append(
                "flow needs max_depth > 0, dynamic_sigmas > 0 and non-negative sigmas; found "
                f"{self.max_depth}, {self.dynamic_sigmas}, {sigmas}"
            )
        radii = (self.open_px, self.photo_open_px, self.hidden_photo_px, self.dilate_px, self.along_px, self.behind_px)
        if self.stride < 1 or min(radii) < 0:
            out.append(f"flow needs stride >= 1 and open/dilate radii >= 0; found {self.stride}, {radii}")
        if not -1 <= self.photo_min_zncc <= 1 or self.photo_window < 3 or self.photo_window % 2 == 0:
            out.append(
                "flow needs -1 <= photo_min_zncc <= 1 and an odd photo_window >= 3; found "
                f"{self.photo_min_zncc}, {self.photo_window}"
            )
        if min(self.along_min_px, self.grow_min_px, self.group_reach_px, self.group_min_px) < 0:
            out.append(
                "flow needs along_min_px, grow_min_px, group_reach_px and group_min_px >= 0; found "
                f"{self.along_min_px}, {self.grow_min_px}, {self.group_reach_px}, {self.group_min_px}"
            )
        if not self.photo_depth_share > 0:
            out.append(f"flow needs photo_depth_share > 0 (> 1: whole windows); found {self.photo_depth_share}")
        if self.photo_blur_px < 0 or self.photo_min_var < 0 or self.group_share <= 0 or self.group_depth_step <= 0:
            out.append(
                "flow needs photo_blur_px >= 0, photo_min_var >= 0, group_share > 0 and group_depth_step > 0; found "
                f"{self.photo_blur_px}, {self.photo_min_var}, {self.group_share}, {self.group_depth_step}"
            )
        return out


def camera_points(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W, 3) float64 points d K^-1 [u, v, 1] (eq. 2) of every pixel; NaN where depth is not finite."""
    rays = pixel_rays(K, depth.shape[1], depth.shape[0])
    z = np.where(np.isfinite(depth), depth, np.nan).astype(np.float64)
    points = np.empty(rays.shape)
    for c in range(3):  # component by component: numpy broadcasts z[..., None] at twice the cost
        np.multiply(rays[..., c], z, out=points[..., c])
    return points


def rigid_flow_3d(points_prev: np.ndarray, T_prev_cur: np.ndarray) -> np.ndarray:
    """3D flow (eq. 6) of static points: X_cur - X_prev, (..., 3) in metres.

    points_prev: (..., 3) in the previous camera; X_cur = inv(T_prev_cur) X_prev
    is the same point in the current camera under the rigid motion.
    """
    T = inv_T(T_prev_cur)
    return transform_points(T, points_prev) - points_prev


def project_flow(points_prev: np.ndarray, flow_3d: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """2D flow (eq. 7) of (H, W, 3) points moved by their 3D flow: ((H, W, 2) px, (H, W) bool in front of camera)."""
    h, w = points_prev.shape[:2]
    moved = points_prev + flow_3d
    z = moved[..., 2]
    front = np.isfinite(z) & (z > 1e-3)
    flow = linear(K, moved)[..., :2]
    with np.errstate(divide="ignore", invalid="ignore"):
        flow /= z[..., None]
    flow[..., 0] -= np.arange(w, dtype=flow.dtype)
    flow[..., 1] -= np.arange(h, dtype=flow.dtype)[:, None]
    flow[~front] = np.nan
    return flow, front


@dataclass(frozen=True)
class Consistency:
    """How well each point of frame a, rigidly moved into frame b, meets frame b's measurement.

    score: (h, w) float32 normalised distance (see FlowConfig), inf where a has no point or
    b measures nothing at the projection; nearer: (h, w) bool, b measures a point clearly in
    front of the prediction (an occluder, or something that came closer); target: (h, w)
    int64 flat index of the b pixel nearest the projection (-1 where none); flow: (h, w, 2)
    float32 rigid flow from a to b in grid px (eq. 7 for the static scene), NaN where a has no
    point, the moved point is behind b's camera or the pixel was not evaluated.
    """

    score: np.ndarray
    nearer: np.ndarray
    target: np.ndarray
    flow: np.ndarray


def rigid_consistency(
    points_a: np.ndarray,
    T_b_a: np.ndarray,
    points_b: np.ndarray,
    K: np.ndarray,
    baseline: float,
    cfg: FlowConfig,
    only: np.ndarray | None = None,
) -> Consistency:
    """Compare frame a's points (h, w, 3), moved by T_b_a (4, 4) into frame b, with b's points (h, w, 3;
    float32 ones, GridFrame.points32, are used as they are).

    b's surface is sampled bilinearly at the sub-pixel projection (nearest pixel where the
    four neighbours are not all measured). The 3D difference is split along and across the
    viewing ray and divided by the stereo standard deviations there. K: (3, 3) of the grid.
    only: flat indices of the a pixels to evaluate (the others get score inf), default all.
    """
    h, w = points_a.shape[:2]
    f = float(K[0, 0])
    flat_a = points_a.reshape(-1, 3)
    chosen = flat_a if only is None else flat_a[only]
    # (N, 3) in camera b, NaN where a has none: one cv2.transform of [R | t] in float64 (transform_points
    # adds t in numpy: 1.6 against 0.3 ms on 10^5 points; it differs in the last bit of float64 only)
    moved = cv2.transform(chosen.reshape(-1, 1, 3), np.ascontiguousarray(T_b_a[:3], np.float64))
    moved = moved.reshape(-1, 3).astype(np.float32)
    # the arithmetic below on contiguous components: numpy is slow on strided columns and on a broadcast
    # last axis (uv = xy / z[:, None] cost 1.2 ms of 10^5 points, u and v apart 0.13 ms), same results
    mx, my, z = np.ascontiguousarray(moved.T)
    with np.errstate(divide="ignore", invalid="ignore"):
        projected = linear(K.astype(np.float32), moved)
        u, v = projected[:, 0] / z, projected[:, 1] / z
        front = z > 1e-3
        seen = front & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    flow = _rigid_flow(u, v, front, h, w, only)
    unseen = np.flatnonzero(~seen)
    u[unseen], v[unseen] = -1.0, -1.0  # sampled as nothing (the border), marked unseen below
    sample, nearest = _sample_points(points_b.astype(np.float32, copy=False), u, v)
    with np.errstate(divide="ignore", invalid="ignore"):
        dx, dy, dz = sample[:, 0] - mx, sample[:, 1] - my, sample[:, 2] - z
        along = (dx * mx + dy * my + dz * z) / np.sqrt(mx * mx + my * my + z * z)
        across = np.sqrt(np.maximum(dx * dx + dy * dy + dz * dz - along**2, 0.0))
        sigma_par = cfg.sigma_floor_m + z**2 * np.float32(cfg.disparity_sigma_px / (f * baseline))
        sigma_perp = cfg.sigma_floor_m + z * np.float32(cfg.pixel_sigma_px / f)
        s = np.hypot(along / sigma_par, across / sigma_perp)
        measured = seen & np.isfinite(s)
        nearer_here = measured & (along < -cfg.dynamic_sigmas * sigma_par)
    if only is None:  # every pixel evaluated: no scatter
        score = np.where(measured, s, np.float32(np.inf))
        nearer, target = nearer_here, np.where(seen, nearest, -1)
    else:
        index = np.asarray(only, np.int64)
        score = np.full(h * w, np.inf, np.float32)
        nearer = np.zeros(h * w, bool)
        target = np.full(h * w, -1, np.int64)
        score[index[measured]] = s[measured]
        nearer[index] = nearer_here
        target[index[seen]] = nearest[seen]
    return Consistency(score.reshape(h, w), nearer.reshape(h, w), target.reshape(h, w), flow)


def _rigid_flow(u: np.ndarray, v: np.ndarray, front: np.ndarray, h: int, w: int, only: np.ndarray | None) -> np.ndarray:
    """(h, w, 2) float32 flow (u, v) - pixel of the evaluated pixels (all, or the flat indices only) whose
    moved point is in front of the camera (front), NaN elsewhere. u, v: (N,) float32 projections."""
    grid = pixel_grid(h, w).reshape(-1, 2)
    if only is None:
        flow = np.empty((h * w, 2), np.float32)
        np.subtract(u, grid[:, 0], out=flow[:, 0])
        np.subtract(v, grid[:, 1], out=flow[:, 1])
        flow[np.flatnonzero(~front)] = np.nan  # (indices: a boolean mask over rows of 2 costs twice as much)
        return flow.reshape(h, w, 2)
    flow = np.full((h * w, 2), np.nan, np.float32)
    index = np.asarray(only, np.int64)
    flow[index, 0] = u - grid[index, 0]
    flow[index, 1] = v - grid[index, 1]
    flow[index[~front]] = np.nan
    return flow.reshape(h, w, 2)


_REMAP_COLS = 1024


def _sample_points(points: np.ndarray, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear samples (N, 3) of a (h, w, 3) float32 point grid at the (N,) positions u, v (finite), and
    the flat index (N,) of the nearest pixel (-1 outside the grid); where a neighbour is unmeasured the
    nearest pixel's point is used, NaN outside. Bilinear weights are OpenCV's (cv2.remap, steps of 1/32 px)."""
    h, w = points.shape[:2]
    n = len(u)
    if n == 0:
        return np.zeros((0, 3), np.float32), np.zeros(0, np.int64)
    rows = -(-n // _REMAP_COLS)  # cv2.remap wants fewer than 2^15 rows and columns: sample in a block
    maps = np.full((rows * _REMAP_COLS, 2), -1.0, np.float32)
    maps[:n, 0], maps[:n, 1] = u, v
    nan = (float("nan"),) * 3
    block = maps.reshape(rows, _REMAP_COLS, 2)
    bilinear = cv2.remap(points, block, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=nan)
    bilinear = bilinear.reshape(-1, 3)[:n]
    col, row = np.round(u).astype(np.int64), np.round(v).astype(np.int64)
    inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    nearest = np.where(inside, row * w + col, -1)
    fix = np.flatnonzero(~np.isfinite(bilinear[:, 0] + bilinear[:, 1] + bilinear[:, 2]) & inside)  # any not finite
    bilinear[fix] = points.reshape(-1, 3)[nearest[fix]]
    return bilinear, nearest


def occluder_pixels(forward: Consistency) -> np.ndarray:
    """Flat indices of the frame-t pixels that measure something nearer than a moved t-1 point:
    the only ones whose own consistency dynamic_mask needs (pass them as ``only``)."""
    return np.unique(forward.target[forward.nearer & (forward.target >= 0)])


def nearer_split(forward: Consistency, backward: Consistency, cfg: FlowConfig) -> tuple[np.ndarray, np.ndarray]:
    """Where frame b measures something nearer than frame a's moved point, (occluded, hidden) (h, w) bool
    over frame a: the nearer thing is itself static (its backward score is at most cfg.dynamic_sigmas), so
    the point is merely occluded; or it is not: a mover hides the point in b, or the point came closer.
    forward, backward as for dynamic_mask."""
    static_b = (backward.score <= cfg.dynamic_sigmas).reshape(-1)
    target = forward.target.reshape(-1)
    nearer = forward.nearer.reshape(-1) & (target >= 0)
    static_there = np.take(static_b, np.maximum(target, 0))  # (take: half the time of indexing)
    shape = forward.score.shape
    return (nearer & static_there).reshape(shape), (nearer & ~static_there).reshape(shape)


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
    return movers.opening(mask, cfg.open_px)


def hidden_by_mover(forward: Consistency, backward: Consistency, cfg: FlowConfig) -> np.ndarray:
    """(h, w) bool over frame a: frame b measures something nearer than the moved point that is not
    itself static (its backward score exceeds cfg.dynamic_sigmas): a mover hides the point in b, or the
    point came closer; dynamic_mask counts these as dynamic. forward, backward as for dynamic_mask."""
    return nearer_split(forward, backward, cfg)[1]


def resize_labels(
    flow: np.ndarray,
    valid: np.ndarray,
    dynamic: np.ndarray,
    width: int,
    height: int,
    scale: tuple[float, float] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Resize full-resolution labels to (height, width).

    Flow vectors are averaged over the valid pixels under each target pixel
    (area resampling) and multiplied by scale (default: the size ratio; pass
    target size / input image size when flow is in input pixels on a
    sub-sampled grid); a target pixel is valid
    when at least half of its area is valid and it is not dynamic, dynamic when
    at least a quarter of its area is dynamic. Returns flow (height, width, 2) float32, valid and dynamic bool.
    """
    h, w = valid.shape
    size, area = (width, height), cv2.INTER_AREA
    den = cv2.resize(valid.astype(np.float32), size, interpolation=area)
    valid_small = den >= 0.5
    dynamic_small = cv2.resize(dynamic.astype(np.float32), size, interpolation=area) >= 0.25
    valid_small &= ~dynamic_small  # a label pixel touching a mover carries no flow
    small = np.empty((height, width, 2), np.float32)
    zero = np.float32(0.0)
    for c, ratio in enumerate((width / w, height / h) if scale is None else scale):  # channel by channel:
        num = cv2.resize(np.where(valid, flow[..., c], zero).astype(np.float32), size, interpolation=area)
        with np.errstate(divide="ignore", invalid="ignore"):  # numpy is slow on a last axis of 2
            small[..., c] = np.where(valid_small, num / den * np.float32(ratio), zero)
    return small, valid_small, dynamic_small


# --- the flow stage of one pair -----------------------------------------------------------------


def grid_K(K: np.ndarray, stride: int) -> np.ndarray:
    """Intrinsics of the grid of every stride-th pixel (pixel (u, v) of the grid is (s u, s v))."""
    out = K.astype(np.float64).copy()
    out[:2] /= stride
    return out


@dataclass(frozen=True)
class DenseLabels:
    """The labels on the flow stage's grid (every stride-th input pixel, (h, w)): flow (h, w, 2)
    float32 in input pixels (NaN where undefined), valid and dynamic bool, the previous frame's
    depth (m, inf invalid) there, and the stride."""

    flow: np.ndarray
    valid: np.ndarray
    dynamic: np.ndarray
    depth_prev: np.ndarray
    stride: int


@dataclass(frozen=True)
class FlowLabels:
    """The flow stage's labels of one pair: flow (h, w, 2) float32 px, valid and dynamic (h, w) bool at
    the training resolution (FlowConfig.width x height), and the same on the stage's own grid."""

    flow: np.ndarray
    valid: np.ndarray
    dynamic: np.ndarray
    dense: DenseLabels


@dataclass(frozen=True)
class GridFrame:
    """One frame as the flow stage sees it: points (h, w, 3) float64 in its camera on the grid of every
    stride-th pixel (NaN invalid) and its left image (H, W) grey or (H, W, 3) RGB uint8; grey: the
    image on the grid as the photometric check compares it (grid_grey), None to make it when needed."""

    points: np.ndarray
    image: np.ndarray
    grey: np.ndarray | None = None

    @functools.cached_property
    def points32(self) -> np.ndarray:
        """The points in float32, as frame b of rigid_consistency samples them (made once: a frame is
        frame b of up to four consistency checks)."""
        return self.points.astype(np.float32)


def grid_grey(image: np.ndarray, cfg: FlowConfig) -> np.ndarray | None:
    """(h, w) float32: the image on the flow grid as the photometric check compares it (None when the
    check is off, photo_min_zncc <= -1)."""
    return movers.grid_image(image, cfg.stride, cfg.photo_blur_px) if cfg.photo_min_zncc > -1 else None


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
    (labelgen.stages.movers.photometric_mask; where the geometric check passes a pixel, a window across a
    depth step is judged by its part at the centre's depth, movers.SameDepthWindows), where a point hidden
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
        same_depth = movers.SameDepthWindows(image_a, depth_a, cfg.photo_window, cfg.group_depth_step)
    photo_args = (cfg.photo_min_zncc, cfg.photo_depth_share, cfg.photo_min_var)
    stats_a = movers.window_stats(image_a, cfg.photo_window) if cfg.photo_min_zncc > -1 else None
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
        near_hid = movers.dilate(hid, cfg.hidden_photo_px)  # evidence there says only that a mover hides it
        weak |= np.isfinite(forward.score) & (forward.score > cfg.group_sigmas) & ~hid
        if cfg.photo_min_zncc > -1:
            image_b = _grey_of(b, cfg)
            warped = movers.warp(image_b, forward.flow)
            zncc, var = movers.window_zncc(image_a, warped, cfg.photo_window, stats_a)
            raw = movers.photometric_mask(zncc, var, cfg.photo_min_zncc, cfg.photo_min_var, 0)
            # a static pixel beside a mover: judged by its window's part at its own depth
            flagged = raw if same_depth is None else (raw & geo) | same_depth.clear(raw & ~geo, warped, *photo_args)
            photo = movers.opening(flagged, cfg.photo_open_px) & np.isfinite(a.points[..., 2])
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
    regions = movers.depth_regions(depth_a, cfg.group_depth_step, within=mask | weak)
    seeds = movers.large_parts(mask, cfg.group_min_px)  # specks of stereo noise take no region
    mask = movers.grow_to_regions(seeds, regions, cfg.group_share, cfg.group_reach_px) | mask | unvouched
    if cfg.fill_holes:
        mask = movers.fill_holes(mask)
    mask = movers.dilate_along(mask, depth_a, cfg.along_px, cfg.group_depth_step, cfg.along_min_px)
    grows = movers.large_parts(mask, cfg.grow_min_px)  # specks on the static scene do not grow
    grown = movers.dilate_behind(grows, depth_a, cfg.behind_px, cfg.group_depth_step)
    return movers.dilate(grown, cfg.dilate_px) | mask


def flow_labels(
    prev: GridFrame,
    depth_prev: np.ndarray,
    cur: GridFrame,
    T_prev_cur: np.ndarray,
    K: np.ndarray,
    baseline: float,
    source_size: tuple[int, int],
    cfg: FlowConfig,
    before: tuple[GridFrame, np.ndarray] | None = None,
) -> FlowLabels:
    """3D flow (eq. 6), the dynamic mask and the projected 2D flow (eq. 7) of one registered pair.

    prev, cur: frames t-1 and t on the grid of every cfg.stride-th pixel; depth_prev: (h, w) m of
    frame t-1 on that grid (inf invalid); T_prev_cur: (4, 4) pose of camera t in camera t-1; K: (3, 3)
    intrinsics at the input resolution; baseline: m; source_size: (W, H) px of the input images.
    before: frame t-2 and T_before_prev (4, 4), the pose of camera t-1 in camera t-2, for the
    three-frame check (used when cfg.three_frames).
    """
    stride = cfg.stride
    K = grid_K(K, stride)
    others = [(cur, inv_T(T_prev_cur))]
    if before is not None and cfg.three_frames:
        others.append(before)
    # eqs. 6-7 for the static scene: each point moved rigidly into frame t and projected, which the
    # consistency check against frame t computes anyway
    forwards = [rigid_consistency(prev.points, T_b_a, b.points32, K, baseline, cfg) for b, T_b_a in others]
    dynamic = moving_mask(prev, others, depth_prev, K, baseline, cfg, forwards)
    flow = forwards[0].flow * np.float32(stride)  # in input pixels
    in_front = np.isfinite(flow[..., 0])
    valid = in_front & (depth_prev < cfg.max_depth) & ~dynamic
    w, h = cfg.width, cfg.height
    ratio = (w / source_size[0], h / source_size[1])
    flow_s, valid_s, dynamic_s = resize_labels(flow, valid, dynamic, w, h, scale=ratio)
    return FlowLabels(
        flow_s, valid_s, dynamic_s, DenseLabels(flow.astype(np.float32), valid, dynamic, depth_prev, stride)
    )
