"""Stereo-se3 by ICP between consecutive stereo point clouds (paper Sec. III-A, eqs. 3-5).

Convention: ``prev`` (N, 3) are the points of frame t-1 in its left camera
frame, ``cur`` (M, 3) those of frame t in its own; every transform here is
``T_prev_cur`` (4, 4) float64, the pose of the current camera in the previous
one (``x_prev = T_prev_cur @ x_cur``), so ICP aligns ``cur`` (source) onto
``prev`` (target). Stereo-se3 is ``labelgen.core.se3.log(T_prev_cur)``.

A pair is registered in three steps: an initial guess (:data:`labelgen.stages.guess.GUESSES`), ICP
with a robust kernel, in one or more stages from coarse to fine, behind one
interface (:data:`REGISTRATION`), and the quality gate (labelgen.stages.gate)
that flags a doubtful pair; flagged pairs are kept, never dropped. By default
(``RegistrationConfig.icp = 'fallback'``) a PnP solution is kept as it is and
ICP runs only where PnP has none; ``'always'`` refines every guess, as the paper does.
The config is labelgen.stages.registration_config; the clouds' normals from the
depth image are labelgen.stages.normals.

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

import numpy as np
import open3d as o3d

from labelgen.core.geometry import is_rigid
from labelgen.errors import ConfigError
from labelgen.stages.registration_config import BACKENDS, RegistrationConfig, normal_neighbours, normals_source

_reg = o3d.pipelines.registration
MIN_POINTS = 10  # fewer points after down-sampling: ICP is skipped and the pair fails the gate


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
assert tuple(REGISTRATION) == BACKENDS  # the config validates backend names without importing open3d


def _normal_search(cfg: RegistrationConfig) -> o3d.geometry.KDTreeSearchParamHybrid:
    return o3d.geometry.KDTreeSearchParamHybrid(radius=cfg.normal_radius, max_nn=normal_neighbours(cfg))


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
