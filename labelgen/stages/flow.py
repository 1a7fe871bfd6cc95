"""3D flow and the projected 2D flow of one registered pair (paper Sec. III-A, eqs. 6-7).

All functions are pure numpy. Frames: ``prev`` is frame t-1, ``cur`` frame t;
``T_prev_cur`` (4, 4) maps current-camera coordinates into the previous
camera (the Stereo-se3 of the pair). Pixel centres are integer coordinates.
The consistency checks are labelgen.stages.consistency, the dynamic mask labelgen.stages.movers.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from labelgen.core.geometry import inv_T, linear, transform_points
from labelgen.stages.consistency import rigid_consistency
from labelgen.stages.depth import pixel_rays
from labelgen.stages.movers import moving_mask


@dataclass(frozen=True)
class FlowConfig:
    """Training resolution, the depth range that yields flow labels, and the dynamic-mask rule.

    A pixel is dynamic when its rigidly moved point misses frame t's surface by more than dynamic_sigmas
    stereo standard deviations (along the viewing ray z^2 disparity_sigma_px / (f b), across it
    z pixel_sigma_px / f, each plus sigma_floor_m; an occluding static point excuses it) or when its
    neighbourhood no longer matches frame t's image (photo_*). The mask then grows over depth-continuous
    regions (group_*) and a mover's edges and outline (along_px, behind_px, dilate_px), so that a partly
    detected mover is masked whole (labelgen.stages.movers.moving_mask). Defaults: bench/label_accuracy.py.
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
    photo_open_px: int = 2  # opening radius of the photometric mask, grid px
    photo_depth_share: float = 0.2  # a window across a depth step: its part at the centre's depth (> 1: off)
    group_share: float = 0.5  # a depth-continuous region this much masked is masked whole (> 1: off)
    group_depth_step: float = 0.05  # relative depth step that separates regions
    group_sigmas: float = 1.5  # regions grow only over pixels with this much geometric residual,
    group_zncc: float = 0.9  # or correlating below this, or too untextured to check
    group_reach_px: int = 15  # a region is taken only this near the masked pixels (0: whole), grid px
    group_min_px: int = 300  # only the mask's parts at least this large take regions (0: all), grid px
    confirm_hidden: bool = True  # a point a mover hides in one frame is dynamic only if no other frame sees it static
    hidden_photo_px: int = 6  # nor does the photometric check count this close to where a mover hides it, grid px
    hidden_seeds_regions: bool = False  # such unvouched hidden points join the mask after the regions (True: before)
    group_unchecked: bool = True  # regions also grow over pixels that no other frame can check
    fill_holes: bool = True  # mask what the mask encloses (the untextured inside of a mover)
    dilate_px: int = 1  # final dilation of the dynamic mask, grid px
    along_px: int = 2  # before it, the mask grows this far over what is not behind it (a mover's edges)
    along_min_px: int = 1000  # from the parts of the mask at least this large only (0: all), grid px
    behind_px: int = 2  # then this far over what lies behind it (a mover's outline), grid px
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
