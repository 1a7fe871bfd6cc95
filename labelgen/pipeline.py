"""Label one frame pair the way paper Sec. III-A does, and a whole sequence pair by pair.

disparity -> depth (eq. 1) -> depth band d1 < d < d2 -> point clouds (eq. 2)
-> ICP: Stereo-se3 = log(T) (eqs. 3-5) -> 3D flow (eq. 6) and the dynamic mask
-> synthetic 2D flow by projection (eq. 7), resized to the training resolution
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
import open3d as o3d

from labelgen.core import se3
from labelgen.core.geometry import inv_T
from labelgen.errors import ConfigError
from labelgen.readers.base import SequenceReader, StereoFrame
from labelgen.stages.depth import DEPTH_BANDS, DepthBand, back_project, band_mask, disparity_to_depth
from labelgen.stages.disparity import DisparityConfig, compute_disparity
from labelgen.stages.flow import (
    FlowConfig,
    camera_points,
    dynamic_mask,
    occluder_pixels,
    project_flow,
    resize_labels,
    rigid_consistency,
    rigid_flow_3d,
)
from labelgen.stages.guess import PnpInputs, gyro_rotation, initial_guess
from labelgen.stages.registration import RegistrationConfig, prepare_cloud, quality_gate, register


@dataclass(frozen=True)
class LabelConfig:
    """The whole label pipeline; ``band`` None takes the dataset's default from DEPTH_BANDS."""

    disparity: DisparityConfig = field(default_factory=DisparityConfig)
    band: tuple[float, float] | None = None
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
    flow: FlowConfig = field(default_factory=FlowConfig)

    def depth_band(self, dataset: str) -> DepthBand:
        if self.band is not None:
            return DepthBand(*self.band)
        key = "euroc" if dataset == "euroc" else "kitti"
        return DepthBand(*DEPTH_BANDS[key])


@dataclass(frozen=True)
class FrameGeometry:
    """Stereo geometry of one frame: depth (H, W) float32 m (inf invalid), the ICP cloud (N, 3)
    of the pixels inside the depth band, and the dense grid of the flow stage: every
    FlowConfig.stride-th pixel, its depth (h, w) and points (h, w, 3) in the camera (NaN invalid)."""

    depth: np.ndarray
    grid_depth: np.ndarray
    points: np.ndarray
    cloud: o3d.geometry.PointCloud  # prepared for registration (down-sampled, normals)
    seconds: dict[str, float]


@dataclass(frozen=True)
class PairResult:
    """Labels of the pair (t-1, t).

    T_prev_cur (4, 4): pose of camera t in camera t-1; se3 (6,) its log [omega, rho].
    flow (h, w, 2) float32 px at the training resolution, valid and dynamic (h, w) bool.
    valid_pair False with a reason when the quality gate rejects the registration.
    """

    index_prev: int
    index_cur: int
    T_prev_cur: np.ndarray
    se3: np.ndarray
    valid_pair: bool
    reject_reason: str | None
    fitness: float
    inlier_rmse: float
    inliers: int
    flow: np.ndarray
    valid: np.ndarray
    dynamic: np.ndarray
    seconds: dict[str, float]
    dense: DenseLabels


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


def frame_geometry(frame: StereoFrame, cfg: LabelConfig) -> FrameGeometry:
    """Disparity, depth (eq. 1), back-projection (eq. 2) and the in-band ICP cloud of one frame."""
    t0 = time.perf_counter()
    disparity = compute_disparity(frame.left, frame.right, cfg.disparity)
    t1 = time.perf_counter()
    depth = disparity_to_depth(disparity, float(frame.K[0, 0]), frame.baseline)
    points_in_band, _ = back_project(depth, frame.K, band_mask(depth, cfg.depth_band(frame.dataset)))
    cloud = prepare_cloud(points_in_band, cfg.registration)
    s = cfg.flow.stride
    grid_depth = depth[::s, ::s]
    points = camera_points(grid_depth, grid_K(frame.K, s))
    t2 = time.perf_counter()
    return FrameGeometry(depth, grid_depth, points, cloud, {"disparity": t1 - t0, "depth": t2 - t1})


def grid_K(K: np.ndarray, stride: int) -> np.ndarray:
    """Intrinsics of the grid of every stride-th pixel (pixel (u, v) of the grid is (s u, s v))."""
    out = K.astype(np.float64).copy()
    out[:2] /= stride
    return out


def label_pair(
    prev: StereoFrame,
    cur: StereoFrame,
    geo_prev: FrameGeometry,
    geo_cur: FrameGeometry,
    previous_T: np.ndarray | None,
    cfg: LabelConfig,
) -> PairResult:
    """Stereo-se3, 3D flow, dynamic mask and 2D flow of one pair (paper Sec. III-A)."""
    t0 = time.perf_counter()
    rc = cfg.registration
    pnp = PnpInputs(prev.left, cur.left, geo_prev.depth, cur.K) if rc.guess == "pnp" else None
    guess = initial_guess(rc.guess, previous_T, cur.imu, cur.T_cam_imu, pnp)
    reg = register(geo_prev.cloud, geo_cur.cloud, guess, rc)  # eqs. 3-4
    valid_pair, reason = quality_gate(reg, rc, previous_T, gyro_rotation(cur.imu, cur.T_cam_imu))
    t1 = time.perf_counter()
    stride = cfg.flow.stride
    K = grid_K(cur.K, stride)
    flow_3d = rigid_flow_3d(geo_prev.points, reg.T_prev_cur)  # eq. 6 for the static scene
    T_cur_prev = inv_T(reg.T_prev_cur)
    forward = rigid_consistency(geo_prev.points, T_cur_prev, geo_cur.points, K, cur.baseline, cfg.flow)
    backward = rigid_consistency(
        geo_cur.points, reg.T_prev_cur, geo_prev.points, K, cur.baseline, cfg.flow, only=occluder_pixels(forward)
    )
    dynamic = dynamic_mask(forward, backward, cfg.flow)
    flow, in_front = project_flow(geo_prev.points, flow_3d, K)  # eq. 7, in grid pixels
    flow *= stride  # in input pixels
    valid = in_front & (geo_prev.grid_depth < cfg.flow.max_depth) & ~dynamic
    w, h = cfg.flow.width, cfg.flow.height
    ratio = (w / geo_prev.depth.shape[1], h / geo_prev.depth.shape[0])
    flow_s, valid_s, dynamic_s = resize_labels(flow, valid, dynamic, w, h, scale=ratio)
    t2 = time.perf_counter()
    return PairResult(
        index_prev=prev.index,
        index_cur=cur.index,
        T_prev_cur=reg.T_prev_cur,
        se3=se3.log(reg.T_prev_cur),
        valid_pair=valid_pair,
        reject_reason=reason,
        fitness=reg.fitness,
        inlier_rmse=reg.inlier_rmse,
        inliers=reg.inliers,
        flow=flow_s,
        valid=valid_s,
        dynamic=dynamic_s,
        seconds={**geo_cur.seconds, "registration": t1 - t0, "flow": t2 - t1},
        dense=DenseLabels(flow.astype(np.float32), valid, dynamic, geo_prev.grid_depth, stride),
    )


def label_sequence(reader: SequenceReader, cfg: LabelConfig, start: int = 0, stop: int | None = None) -> Iterator:
    """Yield (prev frame, cur frame, PairResult) for pairs (k-1, k), start < k < stop.

    The previous frame's geometry is reused; the previous accepted motion
    seeds the next pair's constant-velocity guess.
    """
    stop = len(reader) if stop is None else stop
    if not 0 <= start < stop <= len(reader):
        raise ConfigError(f"pair range {start}..{stop} is outside the sequence of {len(reader)} frames")
    prev = reader[start]
    geo_prev = frame_geometry(prev, cfg)
    previous_T = None
    for k in range(start + 1, stop):
        t0 = time.perf_counter()
        cur = reader[k]
        read = time.perf_counter() - t0
        geo_cur = frame_geometry(cur, cfg)
        result = label_pair(prev, cur, geo_prev, geo_cur, previous_T, cfg)
        result.seconds["read"] = read
        yield prev, cur, result
        if result.valid_pair:
            previous_T = result.T_prev_cur
        prev, geo_prev = cur, geo_cur
