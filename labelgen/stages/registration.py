"""Stereo-se3 by ICP between consecutive stereo point clouds (paper Sec. III-A, eqs. 3-5).

Convention: ``prev`` (N, 3) are the points of frame t-1 in its left camera
frame, ``cur`` (M, 3) those of frame t in its own; every transform here is
``T_prev_cur`` (4, 4) float64, the pose of the current camera in the previous
one (``x_prev = T_prev_cur @ x_cur``), so ICP aligns ``cur`` (source) onto
``prev`` (target). Stereo-se3 is ``labelgen.core.se3.log(T_prev_cur)``.

A pair is registered in three steps: an initial guess (:data:`labelgen.stages.guess.GUESSES`), ICP
with a robust kernel, in one or more stages from coarse to fine, behind one
interface (:data:`REGISTRATION`), and a quality gate (:func:`quality_gate`)
that flags a doubtful pair; flagged pairs are kept, never dropped. By default
(``RegistrationConfig.icp = 'fallback'``) a PnP solution is kept as it is and
ICP runs only where PnP has none; ``'always'`` refines every guess, as the paper does.

Stereo depth noise grows with z^2 and a street canyon barely constrains
forward motion, so ICP cannot find a motion far from its guess, and a wide
kernel or voxel averaging lets the noise pull the estimate away from the
truth. The defaults therefore start from a tracked-feature PnP guess and let
ICP move it only a little: one stage, a tight Tukey kernel, a pixel-strided
(not voxel-averaged) cloud.

Threads: open3d runs on as many threads as ``o3d.utility.set_max_threads``
allows (it ignores OMP_NUM_THREADS), OpenCV (the PnP guess) on
``cv2.setNumThreads`` and kiss-icp on ``cfg.kiss_threads``. This module never
changes the global settings, so a caller that runs one worker per core sets
the first two to 1 once, and kiss_threads to 1.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from labelgen.core import configtree
from labelgen.core.geometry import is_rigid, rotation_angle_deg
from labelgen.errors import ConfigError
from labelgen.stages.guess import GUESSES, Guess

_reg = o3d.pipelines.registration
MIN_POINTS = 10  # fewer points after down-sampling: ICP is skipped and the pair fails the gate
KERNELS = ("tukey", "huber", "none")
ICP_MODES = ("fallback", "always")
SAMPLINGS = ("stride", "voxel")
NORMALS = ("image", "open3d")


@dataclass(frozen=True)
class RegistrationConfig:
    """How a pair of stereo clouds is registered and when the result is trusted.

    backend: a REGISTRATION key. guess: a GUESSES key.
    sampling: 'stride' keeps every k-th point so that at most max_points
    remain (on a cloud from back_project that is a regular pixel grid, which
    keeps the image-space density: most points where stereo depth is
    precise); 'voxel' averages the points of each voxel_size (m) voxel, which
    biases ICP on noisy stereo clouds. voxel_size is also kiss-icp's map
    resolution. The clouds' normals score the gate's point-to-plane RMSE and give ICP its planes
    (GICP its covariances). normals: 'image' fits each point's normal to the in-band points of the
    flow stage's grid (every FlowConfig.stride-th pixel of the depth image) within normal_window
    grid pixels of it, a (2 normal_window + 1)^2 window (grid_normals: 5 ms a KITTI frame against
    open3d's 19; the gate's RMSE 5-7 % lower on streets and rooms, 20 % on the highway, and it
    rejects right and wrong poses as before: README); they only score the gate: where ICP runs on
    clouds with them, it runs on copies with open3d's. 'open3d' searches the cloud itself with
    open3d's KD-tree; so do clouds sampled by 'voxel', whose points are no pixels, and arrays given
    to register(). None (default): 'image' where ICP is only PnP's fallback (guess 'pnp', icp
    'fallback'), 'open3d' where it runs on every pair (normals_source).
    normal_radius: m, the 'open3d' neighbourhood, of at most normal_neighbours points; None: 15
    where ICP is only PnP's fallback (guess 'pnp', icp 'fallback'), so that the normals mostly
    score the gate's point-to-plane RMSE (1 % above that of 30 neighbours, at two thirds of the
    time), and 30 where ICP runs on every pair (GICP takes its covariances from them).
    max_correspondence_distance and kernel_scale: m, one ICP stage of up to
    max_iterations iterations per entry, coarse to fine, with the robust
    kernel ('tukey', 'huber' or 'none') at that stage's scale; fitness and
    inlier_rmse are measured at the last distance. The scale is in m for
    point-to-plane; open3d's GICP applies it to each covariance-whitened
    residual component (unitless), and kiss-icp always uses its own
    Geman-McClure kernel with it. kiss_threads: 0 = all cores.
    Gate: min_fitness (inlier fraction of the current cloud: the static scene both frames see, which
    movers taking 30-50 % of the image bring down to 0.17-0.30 on right poses; the former value was
    0.3, README, quality gate), max_inlier_rmse (m, the point-to-plane RMS over the best-fitting
    rmse_share of those inliers), min_inliers, max_translation_jump (m, translation against the
    previous pair's T_prev_cur), max_rotation_vs_gyro (deg, rotation against
    the integrated gyro), min_scale_inliers (with the 'pnp' guess: PnP inliers inside the depth band,
    which fix the length of the step; fewer, or no PnP solution at all, and the scale rests on far
    points or on the previous motion).
    icp: 'fallback' (default) keeps a PnP solution as the label and runs ICP only when PnP has
    none; 'always' refines every guess with ICP as paper Sec. III-A does. On stereo clouds ICP
    pulls small steps towards zero (depth is quantised in layers fixed to the camera, and two
    clouds align best with the layers on top of each other): bench/label_accuracy.py measures
    on 100 EuRoC-like pairs a scale ratio of 0.967 with ICP against 0.990 without and a per-pair
    error of 8.7 % against 2.1 % of the step; on the KITTI-like street 0.50 % against 0.45 %. The clouds score
    the label for the gate either way.
    rmse_share: the RMS is taken over the half of the inliers that fit best (0.5), so that a mover
    covering a third of the image, whose points lie off the static scene's planes, does not fail a
    pose that is right. 1 with max_inlier_rmse 0.08 is the former gate over every inlier: it rejected
    6 of 59 pairs of the KITTI-like street with a truck whose poses were within 0.3-1.0 % of the
    step, and the best-fitting half tells a wrong pose from a right one better on every street
    sequence (README, quality gate).
    guided_below: the 'pnp' guess tracks a second time, through its first solution's warp, when the
    first pass has fewer near inliers than this (labelgen.stages.guess.pnp_solve); 0 keeps the
    single pass, which loses near features at highway speeds (bench/label_accuracy.py, highway).
    """

    backend: str = "o3d-gicp"
    guess: str = "pnp"
    sampling: str = "stride"
    max_points: int = 10000
    voxel_size: float = 0.2
    normals: str | None = None
    normal_window: int = 2
    normal_radius: float = 0.5
    normal_neighbours: int | None = None
    max_correspondence_distance: tuple[float, ...] = (0.2,)
    kernel: str = "tukey"
    kernel_scale: tuple[float, ...] = (0.02,)
    max_iterations: int = 10
    kiss_threads: int = 0
    min_fitness: float = 0.15
    max_inlier_rmse: float = 0.035
    rmse_share: float = 0.5
    min_inliers: int = 1000
    max_translation_jump: float = 0.3
    max_rotation_vs_gyro: float = 0.5
    guided_below: int = 100
    min_scale_inliers: int = 30
    icp: str = "fallback"

    def __post_init__(self) -> None:
        configtree.validate(self)  # also on its own: the registration functions take this config directly

    def problems(self) -> list[str]:
        """What is wrong with this config (empty list: nothing)."""
        out = []
        for what, name, table in (
            ("registration backend", self.backend, REGISTRATION),
            ("initial-guess strategy", self.guess, GUESSES),
        ):
            if name not in table:
                out.append(f"unknown {what} '{name}'; expected one of: {', '.join(table)}")
        for name, value, allowed in (
            ("kernel", self.kernel, KERNELS),
            ("sampling", self.sampling, SAMPLINGS),
            ("icp", self.icp, ICP_MODES),
            ("normals", self.normals or NORMALS[0], NORMALS),  # None: normals_source chooses
        ):
            if value not in allowed:
                out.append(f"unknown registration.{name} '{value}'; expected one of: {', '.join(allowed)}")
        stages, scales = self.max_correspondence_distance, self.kernel_scale
        if not stages or len(scales) != len(stages) or min(*stages, *scales) <= 0:
            out.append(
                "max_correspondence_distance and kernel_scale need the same number of positive values (m), "
                f"found {stages} and {scales}"
            )
        positive = ("max_points", "voxel_size", "normal_window", "normal_radius", "max_iterations", "max_inlier_rmse")
        for name in (*positive, "max_translation_jump", "max_rotation_vs_gyro"):
            if not getattr(self, name) > 0:
                out.append(f"registration.{name} must be positive, found {getattr(self, name)}")
        if self.normal_neighbours is not None and not self.normal_neighbours > 0:
            out.append(f"registration.normal_neighbours must be positive or None, found {self.normal_neighbours}")
        for name in ("min_scale_inliers", "guided_below"):
            if getattr(self, name) < 0:
                out.append(f"registration.{name} must be >= 0, found {getattr(self, name)}")
        if not 0 < self.rmse_share <= 1:
            out.append(f"registration.rmse_share must be in (0, 1] (a share of the inliers), found {self.rmse_share}")
        if not 0 <= self.min_fitness <= 1 or self.min_inliers < 0 or self.kiss_threads < 0:
            out.append(
                "registration needs 0 <= min_fitness <= 1, min_inliers >= 0 and kiss_threads >= 0, found "
                f"{self.min_fitness}, {self.min_inliers}, {self.kiss_threads}"
            )
        return out


@dataclass(frozen=True)
class RegistrationResult:
    """T_prev_cur: (4, 4) float64. fitness: inlier fraction of the down-sampled current
    cloud within the last correspondence distance; inlier_rmse: m, point-to-plane RMS
    over the best-fitting RegistrationConfig.rmse_share of those inliers; inliers: their number.
    iterations: None where the backend does not report it (none of the current ones does).
    seconds: down-sampling, normals, ICP and scoring. backend: the REGISTRATION key used, 'none' where
    ICP was skipped (RegistrationConfig.icp)."""

    T_prev_cur: np.ndarray
    fitness: float
    inlier_rmse: float
    inliers: int
    iterations: int | None
    seconds: float
    backend: str


def _lookup(table: dict, name: str, what: str):
    try:
        return table[name]
    except KeyError:
        raise ConfigError(f"unknown {what} '{name}'; expected one of: {', '.join(table)}") from None


# --- backends: (source, target, init, cfg) -> T_prev_cur, on down-sampled clouds ------------------


def _robust_kernel(name: str, scale: float) -> _reg.RobustKernel:
    if name == "tukey":
        return _reg.TukeyLoss(k=scale)
    if name == "huber":
        return _reg.HuberLoss(k=scale)
    return _reg.L2Loss()


def _stages(cfg: RegistrationConfig):
    return zip(cfg.max_correspondence_distance, cfg.kernel_scale, strict=True)


def _criteria(cfg: RegistrationConfig) -> _reg.ICPConvergenceCriteria:
    return _reg.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=cfg.max_iterations)


def o3d_point_to_plane(source, target, init: np.ndarray, cfg: RegistrationConfig) -> np.ndarray:
    """open3d point-to-plane ICP against the target's normals."""
    T = init
    for distance, scale in _stages(cfg):
        method = _reg.TransformationEstimationPointToPlane(_robust_kernel(cfg.kernel, scale))
        T = _reg.registration_icp(source, target, distance, T, method, _criteria(cfg)).transformation
    return T


def o3d_gicp(source, target, init: np.ndarray, cfg: RegistrationConfig) -> np.ndarray:
    """open3d generalized ICP (plane-to-plane), covariances from both clouds' normals."""
    T = init
    for distance, scale in _stages(cfg):
        method = _reg.TransformationEstimationForGeneralizedICP(epsilon=1e-3, kernel=_robust_kernel(cfg.kernel, scale))
        T = _reg.registration_generalized_icp(source, target, distance, T, method, _criteria(cfg)).transformation
    return T


def kiss_icp(source, target, init: np.ndarray, cfg: RegistrationConfig) -> np.ndarray:
    """kiss-icp 1.3.0 point-to-point ICP of the current points against a voxel map of the previous ones.

    Built from its Registration and VoxelHashMap classes (register_frame is
    frame-to-local-map with its own guess); no KISSConfig, whose
    mapping.voxel_size defaults to None, and no deskewing.
    """
    from kiss_icp.mapping import VoxelHashMap
    from kiss_icp.registration import Registration

    icp = Registration(
        max_num_iterations=cfg.max_iterations, convergence_criterion=1e-4, max_num_threads=cfg.kiss_threads
    )
    voxel_map = VoxelHashMap(voxel_size=cfg.voxel_size, max_distance=1e6, max_points_per_voxel=20)
    voxel_map.add_points(np.asarray(target.points))
    points = np.asarray(source.points)
    T = init
    for distance, scale in _stages(cfg):
        scale = scale if cfg.kernel != "none" else 1e6
        T = icp.align_points_to_map(points, voxel_map, T, max_correspondance_distance=distance, kernel=scale)
    return np.asarray(T, dtype=np.float64)


REGISTRATION: dict[str, Callable[..., np.ndarray]] = {
    "o3d-point-to-plane": o3d_point_to_plane,
    "o3d-gicp": o3d_gicp,
    "kiss-icp": kiss_icp,
}
NEEDS_NORMALS = ("o3d-point-to-plane", "o3d-gicp")  # the backends that read the clouds' normals


def _normal_search(cfg: RegistrationConfig) -> o3d.geometry.KDTreeSearchParamHybrid:
    return o3d.geometry.KDTreeSearchParamHybrid(radius=cfg.normal_radius, max_nn=normal_neighbours(cfg))


def normals_source(cfg: RegistrationConfig) -> str:
    """Where the clouds' normals come from (RegistrationConfig.normals): 'image' or 'open3d'."""
    if cfg.sampling != "stride":
        return "open3d"  # voxel averages are no pixels of the depth image
    if cfg.normals is not None:
        return cfg.normals
    return "image" if icp_is_fallback(cfg) else "open3d"


def normal_neighbours(cfg: RegistrationConfig) -> int:
    """At most how many neighbours a normal is fitted to (RegistrationConfig.normal_neighbours)."""
    if cfg.normal_neighbours is not None:
        return cfg.normal_neighbours
    return 15 if icp_is_fallback(cfg) else 30


def icp_is_fallback(cfg: RegistrationConfig) -> bool:
    """Whether ICP runs only where PnP has no solution (guess 'pnp', icp 'fallback'), not on every pair."""
    return cfg.guess == "pnp" and cfg.icp == "fallback"


def _cloud(points: np.ndarray, cfg: RegistrationConfig, name: str):
    """(N, 3) points -> (down-sampled open3d cloud, non-finite points dropped; the (n,) index of the
    points it keeps, None when voxels average them)."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{name} must be an (N, 3) point array, found shape {points.shape}")
    kept = np.flatnonzero(np.isfinite(points).all(axis=1))
    if cfg.sampling == "stride":
        kept = kept[:: max(1, math.ceil(len(kept) / cfg.max_points))]
        return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[kept])), kept
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[kept]))
    return cloud.voxel_down_sample(cfg.voxel_size), None


def cloud_pixels(mask: np.ndarray, cfg: RegistrationConfig) -> np.ndarray:
    """The pixels of mask (bool, any shape) whose points the cloud keeps: with 'stride' sampling every
    k-th masked pixel in raster order, as _cloud would keep their points (so only those need
    back-projecting); with 'voxel' all of them."""
    if cfg.sampling != "stride":
        return mask
    index = np.flatnonzero(mask)
    kept = np.zeros(mask.size, bool)
    kept[index[:: max(1, math.ceil(len(index) / cfg.max_points))]] = True
    return kept.reshape(mask.shape)


def prepare_cloud(
    points: np.ndarray, cfg: RegistrationConfig, name: str = "cloud", normals: np.ndarray | None = None
) -> o3d.geometry.PointCloud:
    """(N, 3) points -> the down-sampled open3d cloud with normals that register() works on.

    normals: (N, 3) unit normals of the points (grid_normals), kept for the points the sampling keeps;
    None (or with 'voxel' sampling): open3d estimates them (RegistrationConfig.normal_radius).
    A frame's cloud is the current cloud of one pair and the previous cloud of
    the next: preparing it once saves the down-sampling and the normals.
    """
    cloud, kept = _cloud(points, cfg, name)
    if len(cloud.points) < MIN_POINTS:
        return cloud
    if normals is not None and kept is not None:
        cloud.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=np.float64)[kept])
    else:
        cloud.estimate_normals(_normal_search(cfg))
    return cloud


def grid_normals(
    points: np.ndarray, valid: np.ndarray, pixels: np.ndarray, width: int, stride: int, cfg: RegistrationConfig
) -> np.ndarray | None:
    """Unit normals (n, 3) of the cloud's points from the depth image (RegistrationConfig.normals
    'image'), None where open3d is to estimate them ('open3d', or 'voxel' sampling).

    points: (h, w, 3) m, the flow stage's grid (every stride-th pixel, NaN invalid); valid: (h, w) bool,
    the grid pixels inside the depth band (the cloud's own points); pixels: (n,) flat indices of the
    cloud's pixels in the input image of the given width. Each normal is fitted to the valid grid points
    in the (2 normal_window + 1)^2 window around the grid pixel nearest its own.
    """
    if normals_source(cfg) != "image":
        return None
    v, u = np.divmod(np.asarray(pixels, np.int64), width)
    h, w = valid.shape
    rows, cols = np.minimum((v + stride // 2) // stride, h - 1), np.minimum((u + stride // 2) // stride, w - 1)
    return window_normals(points, valid, rows, cols, cfg.normal_window)


def window_normals(points: np.ndarray, valid: np.ndarray, rows: np.ndarray, cols: np.ndarray, radius: int):
    """(n, 3) unit normals at the pixels (rows, cols) of a (h, w, 3) point image: the direction of least
    variance of its valid points (valid: (h, w) bool) in the (2 radius + 1)^2 window around each pixel,
    from box sums of the points and their products (float64: the covariance is a small difference of
    large sums); (0, 0, 1), the camera's axis, where the window holds fewer than 3 valid points."""
    size = (2 * radius + 1, 2 * radius + 1)
    at = np.asarray(rows, np.int64) * points.shape[1] + cols  # flat: np.take in half the time of [rows, cols]

    def window_sum(image: np.ndarray) -> np.ndarray:
        return np.take(cv2.boxFilter(image, -1, size, normalize=False, borderType=cv2.BORDER_CONSTANT), at)

    mask = valid & np.isfinite(points[..., 2])
    x, y, z = (np.where(mask, points[..., k], 0.0).astype(np.float64, copy=False) for k in range(3))
    n = window_sum(mask.astype(np.float64))
    with np.errstate(divide="ignore", invalid="ignore"):
        mx, my, mz = window_sum(x) / n, window_sum(y) / n, window_sum(z) / n
        cov = (
            window_sum(x * x) / n - mx * mx,
            window_sum(x * y) / n - mx * my,
            window_sum(x * z) / n - mx * mz,
            window_sum(y * y) / n - my * my,
            window_sum(y * z) / n - my * mz,
            window_sum(z * z) / n - mz * mz,
        )
    normals = smallest_eigenvectors(*cov)
    normals[~(n >= 3)] = (0.0, 0.0, 1.0)
    return normals


def smallest_eigenvectors(a, b, c, d, e, f) -> np.ndarray:
    """(n, 3) unit eigenvectors of the smallest eigenvalue of the symmetric matrices [[a b c] [b d e]
    [c e f]] ((n,) arrays each), in closed form: the eigenvalue by the trigonometric formula for 3x3
    symmetric matrices, the vector as the largest cross product of two rows of the matrix less that
    eigenvalue (numpy's batched eigh takes 14 ms for 10^4 matrices, this 2). (0, 0, 1) where the
    rows are parallel (a degenerate or non-finite matrix)."""
    q = (a + d + f) / 3
    p = np.sqrt(((a - q) ** 2 + (d - q) ** 2 + (f - q) ** 2 + 2 * (b * b + c * c + e * e)) / 6)
    with np.errstate(divide="ignore", invalid="ignore"):
        A, D, F, B, C, E = (a - q) / p, (d - q) / p, (f - q) / p, b / p, c / p, e / p
        half_det = (A * (D * F - E * E) - B * (B * F - E * C) + C * (B * E - D * C)) / 2
        smallest = q + 2 * p * np.cos(np.arccos(np.clip(half_det, -1, 1)) / 3 + 2 * np.pi / 3)
    smallest = np.where(p > 0, smallest, q)
    a, d, f = a - smallest, d - smallest, f - smallest
    best = nx = ny = nz = None
    for x, y, z in (  # rows (a b c), (b d e), (c e f): the cross product of each two
        (b * e - c * d, c * b - a * e, a * d - b * b),
        (b * f - c * e, c * c - a * f, a * e - b * c),
        (d * f - e * e, e * c - b * f, b * e - d * c),
    ):
        size = x * x + y * y + z * z
        if best is None:
            best, nx, ny, nz = size, x, y, z
            continue
        larger = size > best
        best = np.where(larger, size, best)
        nx, ny, nz = np.where(larger, x, nx), np.where(larger, y, ny), np.where(larger, z, nz)
    norm = np.sqrt(best)
    with np.errstate(divide="ignore", invalid="ignore"):
        normals = np.stack([nx / norm, ny / norm, nz / norm], axis=-1)
    normals[~(norm > 0)] = (0.0, 0.0, 1.0)
    return normals


def register(
    prev: np.ndarray | o3d.geometry.PointCloud,
    cur: np.ndarray | o3d.geometry.PointCloud,
    init_T_prev_cur: np.ndarray,
    cfg: RegistrationConfig,
    refine: bool = True,
) -> RegistrationResult:
    """Eq. 3: ICP of cur (M, 3) onto prev (N, 3), both m in their own camera frames, from init (4, 4).

    Arrays are prepared with prepare_cloud (down-sampled per cfg.sampling,
    non-finite points dropped, normals); prepared clouds are used as they
    are. With fewer than MIN_POINTS points, ICP is skipped: the result is the
    guess with no inliers, which the gate flags. refine False keeps the guess
    (backend 'none'), scored on the clouds like an ICP result. Prepared clouds whose normals came
    from the depth image (normals_source 'image') are registered on copies with open3d's normals.
    """
    backend = _lookup(REGISTRATION, cfg.backend, "registration backend")
    init = np.asarray(init_T_prev_cur, dtype=np.float64)
    if not is_rigid(init):
        raise ValueError(f"init_T_prev_cur must be a (4, 4) rigid transform, found {init}")
    start = time.perf_counter()
    target = prev if isinstance(prev, o3d.geometry.PointCloud) else prepare_cloud(prev, cfg, "prev")
    source = cur if isinstance(cur, o3d.geometry.PointCloud) else prepare_cloud(cur, cfg, "cur")
    if min(len(target.points), len(source.points)) < MIN_POINTS:
        return RegistrationResult(init, 0.0, 0.0, 0, None, time.perf_counter() - start, cfg.backend)
    T = init
    if refine:
        # clouds given prepared carry the depth image's normals (they only score the gate): ICP on copies
        # with open3d's; the clouds prepared here have open3d's already
        copies = cfg.backend in NEEDS_NORMALS and normals_source(cfg) == "image"
        icp_source = _with_kd_tree_normals(source, cfg) if copies and source is cur else source
        icp_target = _with_kd_tree_normals(target, cfg) if copies and target is prev else target
        T = backend(icp_source, icp_target, init, cfg)
    fitness, squares = plane_residuals(source, target, T, cfg.max_correspondence_distance[-1])
    name = cfg.backend if refine else "none"
    rmse = best_share_rms(squares, cfg.rmse_share)
    return RegistrationResult(T, fitness, rmse, len(squares), None, time.perf_counter() - start, name)


def _with_kd_tree_normals(cloud: o3d.geometry.PointCloud, cfg: RegistrationConfig) -> o3d.geometry.PointCloud:
    """A copy of the cloud's points with open3d's normals, for ICP on clouds whose own normals came from
    the depth image (which only score the gate): ICP runs as it did on the code before them."""
    copy = o3d.geometry.PointCloud(cloud.points)
    copy.estimate_normals(_normal_search(cfg))
    return copy


def plane_residuals(source, target, T: np.ndarray, distance: float) -> tuple[float, np.ndarray]:
    """Fitness (inlier fraction of source) and the squared point-to-plane residuals (n,) m^2 of the pairs
    closer than distance, source moved by T onto the prepared target cloud.

    Point-to-plane rather than point-to-point: on sub-sampled clouds the
    nearest neighbour lies a sampling step away even when aligned.
    """
    pairs = np.asarray(_reg.evaluate_registration(source, target, distance, T).correspondence_set)  # (n, 2)
    if len(pairs) == 0:
        return 0.0, np.zeros(0)
    moved = np.asarray(source.points)[pairs[:, 0]] @ T[:3, :3].T + T[:3, 3]
    offset = moved - np.asarray(target.points)[pairs[:, 1]]
    squares = np.einsum("ij,ij->i", offset, np.asarray(target.normals)[pairs[:, 1]]) ** 2
    return len(pairs) / len(source.points), squares


def best_share_rms(squares: np.ndarray, share: float) -> float:
    """RMS (m) over the best-fitting share of the squared residuals (plane_residuals); 0 without any."""
    if len(squares) == 0:
        return 0.0
    keep = max(1, round(share * len(squares)))
    if keep < len(squares):
        squares = np.partition(squares, keep - 1)[:keep]
    return float(np.sqrt(np.mean(squares)))


# --- quality gate ------------------------------------------------------------------------------------


def quality_gate(
    result: RegistrationResult,
    cfg: RegistrationConfig,
    previous_T: np.ndarray | None = None,
    gyro_T: np.ndarray | None = None,
    guess: Guess | None = None,
) -> tuple[bool, str | None]:
    """(valid, reason): whether a registered pair can be trusted, and if not, why ('; '-joined).

    previous_T: the previous pair's T_prev_cur (4, 4), None to skip the jump
    check; gyro_T: the gyro's R_prev_cur, (3, 3) from gyro_rotation or the
    rotation block of a (4, 4) transform, None to skip the gyro check; guess: the
    initial guess (make_guess), None to skip the scale check of the 'pnp' guess.
    """
    T = result.T_prev_cur
    if not is_rigid(T, tol=1e-5):
        return False, "not a rigid transform"
    reasons = []
    if result.inliers < cfg.min_inliers:
        reasons.append(f"too few inliers {result.inliers} < {cfg.min_inliers}")
    if result.fitness < cfg.min_fitness:
        reasons.append(f"low fitness {result.fitness:.2f} < {cfg.min_fitness:.2f}")
    if result.inliers and result.inlier_rmse > cfg.max_inlier_rmse:
        reasons.append(f"rmse {result.inlier_rmse:.3f} m > {cfg.max_inlier_rmse:.3f} m")
    if previous_T is not None:
        jump = float(np.linalg.norm(T[:3, 3] - previous_T[:3, 3]))
        if jump > cfg.max_translation_jump:
            reasons.append(f"jump vs previous motion {jump:.2f} m")
    if gyro_T is not None:
        angle = rotation_angle_deg(np.asarray(gyro_T)[:3, :3].T @ T[:3, :3])
        if angle > cfg.max_rotation_vs_gyro:
            reasons.append(f"rotation disagrees with gyro by {angle:.1f} deg")
    if guess is not None and cfg.guess == "pnp":
        if guess.pnp is None:
            reasons.append("no PnP solution: the step's length comes from the previous motion")
        elif guess.pnp.near_inliers < cfg.min_scale_inliers:
            reasons.append(
                f"scale rests on far points: {guess.pnp.near_inliers} of {guess.pnp.inliers} PnP inliers "
                f"inside the depth band < {cfg.min_scale_inliers}"
            )
    return not reasons, "; ".join(reasons) or None
