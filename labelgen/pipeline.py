"""Label one frame pair the way paper Sec. III-A does, and a whole sequence pair by pair.

disparity -> depth (eq. 1) -> depth band d1 < d < d2 -> point clouds (eq. 2)
-> ICP: Stereo-se3 = log(T) (eqs. 3-5) -> 3D flow (eq. 6) and the dynamic mask
-> synthetic 2D flow by projection (eq. 7), resized to the training resolution
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from operator import attrgetter

import numpy as np
import open3d as o3d

from labelgen.config import LabelConfig
from labelgen.core import se3
from labelgen.core.geometry import inv_T
from labelgen.errors import ConfigError
from labelgen.readers.base import SequenceReader, StereoFrame
from labelgen.stages.depth import back_project, band_mask, disparity_to_depth
from labelgen.stages.disparity import compute_disparity
from labelgen.stages.flow import FlowLabels, GridFrame, camera_points, flow_labels, grid_K
from labelgen.stages.gate import motion_verdict, quality_gate
from labelgen.stages.guess import PnpInputs, gyro_rotation, make_guess
from labelgen.stages.movers import grid_grey, rigid_match_share
from labelgen.stages.normals import grid_normals
from labelgen.stages.registration import RegistrationResult, cloud_pixels, prepare_cloud, register


@dataclass(frozen=True)
class FrameGeometry:
    """Stereo geometry of one frame: depth (H, W) float32 m (inf invalid), the ICP cloud (N, 3)
    of the pixels inside the depth band, and the dense grid of the flow stage: every
    FlowConfig.stride-th pixel, its depth (h, w) and the frame on it (points (h, w, 3) in the camera,
    NaN invalid, and the image; made once, as the frame takes part in up to three pairs' flow stages)."""

    depth: np.ndarray
    grid_depth: np.ndarray
    grid: GridFrame
    cloud: o3d.geometry.PointCloud  # prepared for registration (down-sampled, normals)
    seconds: dict[str, float]

    points = property(attrgetter("grid.points"))


@dataclass(frozen=True)
class PairResult:
    """Labels of the pair (t-1, t).

    registration: the ICP result, whose T_prev_cur (4, 4) is the pose of camera t in camera t-1;
    se3 (6,) its log [omega, rho]. valid_pair False with a reason when the quality gate rejects the
    registration. labels: the flow stage's output (None for a pair registered only); its flow (h, w, 2)
    float32 px at the training resolution, valid and dynamic (h, w) bool are also reachable as
    result.flow, .valid, .dynamic.
    seconds: time per step.
    """

    index_prev: int
    index_cur: int
    registration: RegistrationResult
    se3: np.ndarray
    valid_pair: bool
    reject_reason: str | None
    labels: FlowLabels | None
    seconds: dict[str, float]

    # shorthands for the nested results
    T_prev_cur = property(attrgetter("registration.T_prev_cur"))
    flow = property(attrgetter("labels.flow"))
    valid = property(attrgetter("labels.valid"))
    dynamic = property(attrgetter("labels.dynamic"))
    dense = property(attrgetter("labels.dense"))


def frame_geometry(frame: StereoFrame, cfg: LabelConfig) -> FrameGeometry:
    """Disparity, depth (eq. 1), back-projection (eq. 2) and the in-band ICP cloud of one frame."""
    timer = StepTimer()
    with timer("disparity"):
        disparity = compute_disparity(frame.left, frame.right, cfg.disparity)
    with timer("depth"):
        depth = disparity_to_depth(disparity, float(frame.K[0, 0]), frame.baseline)
        in_band = band_mask(depth, cfg.depth_band(frame.dataset))
        points_in_band, pixels = back_project(depth, frame.K, cloud_pixels(in_band, cfg.registration))
        s = cfg.flow.stride
        grid_depth = depth[::s, ::s]
        grid = GridFrame(camera_points(grid_depth, grid_K(frame.K, s)), frame.left, grid_grey(frame.left, cfg.flow))
        normals = grid_normals(grid.points, in_band[::s, ::s], pixels, depth.shape[1], s, cfg.registration)
        cloud = prepare_cloud(points_in_band, cfg.registration, normals=normals)
    return FrameGeometry(depth, grid_depth, grid, cloud, timer.seconds)


def label_pair(
    prev: StereoFrame,
    cur: StereoFrame,
    geo_prev: FrameGeometry,
    geo_cur: FrameGeometry,
    previous_T: np.ndarray | None,
    cfg: LabelConfig,
    before: tuple[GridFrame, np.ndarray] | None = None,
    flow: bool = True,
) -> PairResult:
    """Stereo-se3, 3D flow, dynamic mask and 2D flow of one pair (paper Sec. III-A).

    before: frame t-2 and the pose (4, 4) of camera t-1 in camera t-2, for the three-frame mask;
    flow False: the registration only (labels None)."""
    timer = StepTimer(dict(geo_cur.seconds))
    with timer("registration"):
        reg, valid_pair, reason = register_pair(prev, cur, geo_prev, geo_cur, previous_T, cfg)
    labels = None
    if flow:
        with timer("flow"):
            # 3D flow and dynamic mask (eq. 6), projected 2D flow at the training resolution (eq. 7)
            size = (geo_prev.depth.shape[1], geo_prev.depth.shape[0])
            a, b = geo_prev.grid, geo_cur.grid
            labels = flow_labels(a, geo_prev.grid_depth, b, reg.T_prev_cur, cur.K, cur.baseline, size, cfg.flow, before)
    return PairResult(prev.index, cur.index, reg, se3.log(reg.T_prev_cur), valid_pair, reason, labels, timer.seconds)


def register_pair(
    prev: StereoFrame,
    cur: StereoFrame,
    geo_prev: FrameGeometry,
    geo_cur: FrameGeometry,
    previous_T: np.ndarray | None,
    cfg: LabelConfig,
) -> tuple[RegistrationResult, bool, str | None]:
    """Stereo-se3 of one pair and the quality gate's verdict: (registration, valid, reason)."""
    rc = cfg.registration
    # initial guess of T_prev_cur: identity, constant velocity, integrated gyro or PnP
    near = cfg.depth_band(cur.dataset).d_max
    pnp = PnpInputs(prev.left, cur.left, geo_prev.depth, cur.K, near, rc.guided_below) if rc.guess == "pnp" else None
    guess = make_guess(rc.guess, previous_T, cur.imu, cur.T_cam_imu, pnp)
    # ICP of the current in-band cloud onto the previous one (eqs. 3-4); by default only where
    # PnP found no solution (registration.icp: ICP shrinks small steps on stereo clouds)
    refine = rc.icp == "always" or guess.pnp is None
    reg = register(geo_prev.cloud, geo_cur.cloud, guess.T, rc, refine=refine)
    # quality gate: fitness, inlier RMSE and count, jump against the previous pair, gyro rotation,
    # and whether the PnP guess had enough near inliers to fix the step's length
    verdict = quality_gate(reg, rc, previous_T, gyro_rotation(cur.imu, cur.T_cam_imu), guess)
    if verdict.valid:  # and last, whether the pose explains the image motion (two frames: as a warm-up judges it)
        K = grid_K(cur.K, cfg.flow.stride)
        share = rigid_match_share(
            geo_prev.grid, geo_prev.grid_depth, geo_cur.grid, inv_T(reg.T_prev_cur), K, cur.baseline, cfg.flow
        )
        verdict = motion_verdict(share)
    return reg, verdict.valid, verdict.reason


class StepTimer:
    """Seconds per named step: ``with timer("flow"): ...`` adds seconds["flow"]."""

    def __init__(self, seconds: dict[str, float] | None = None):
        self.seconds = {} if seconds is None else seconds

    @contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        start = time.perf_counter()
        yield
        self.seconds[name] = time.perf_counter() - start


def label_sequence(
    reader: SequenceReader,
    cfg: LabelConfig,
    start: int = 0,
    stop: int | None = None,
    previous_T: np.ndarray | None = None,
    labels_from: int = 0,
) -> Iterator:
    """Yield (prev frame, cur frame, PairResult) for pairs (k-1, k), start < k < stop.

    The previous frame's geometry is reused; the previous accepted motion
    (:func:`accepted_motion`) seeds the next pair's guess and its jump check.
    previous_T: (4, 4) the accepted motion before pair start + 1 (None: none, as at the start of a
    sequence or shard). The pairs depend on what came before only through it.
    The three-frame mask checks frame k-1 against k-2 as well, with the pair (k-2, k-1)'s motion when
    the quality gate accepted it; the first pair of a range registers (start-1, start) for that, so a
    range labels as it would inside a longer one. Pairs with k < labels_from (warm-up pairs, which
    only carry the motion state forward) are registered only: their labels are None.
    """
    stop = len(reader) if stop is None else stop
    if not 0 <= start < stop <= len(reader):
        raise ConfigError(f"pair range {start}..{stop} is outside the sequence of {len(reader)} frames")
    prev = reader[start]
    geo_prev = frame_geometry(prev, cfg)
    labelled = cfg.flow.three_frames and start + 1 >= labels_from  # else a warm-up pair comes first
    before = _earlier(reader, start, prev, geo_prev, cfg) if labelled else None
    for k in range(start + 1, stop):
        t0 = time.perf_counter()
        cur = reader[k]
        read = time.perf_counter() - t0
        geo_cur = frame_geometry(cur, cfg)
        result = label_pair(prev, cur, geo_prev, geo_cur, previous_T, cfg, before, flow=k >= labels_from)
        result.seconds["read"] = read
        yield prev, cur, result
        previous_T = accepted_motion(previous_T, result)
        before = (geo_prev.grid, result.T_prev_cur) if result.valid_pair else None
        prev, geo_prev = cur, geo_cur


def accepted_motion(previous_T: np.ndarray | None, result) -> np.ndarray | None:
    """The motion state after a pair: its T_prev_cur (4, 4) when the quality gate accepted it, else
    previous_T. result: a PairResult, or a shard record (the same valid_pair and T_prev_cur fields)."""
    return result.T_prev_cur if result.valid_pair else previous_T


def _earlier(reader: SequenceReader, start: int, first: StereoFrame, geo_first: FrameGeometry, cfg: LabelConfig):
    """Frame start-1 and the registered pose of camera `start` in it (None at the sequence's start or
    when the quality gate rejects that pair)."""
    if start == 0:
        return None
    frame = reader[start - 1]
    geo = frame_geometry(frame, cfg)
    reg, valid_pair, _ = register_pair(frame, first, geo, geo_first, None, cfg)  # its flow labels are not needed
    return (geo.grid, reg.T_prev_cur) if valid_pair else None
