"""Turn pipeline results into shard records and shard figures.

A record (labelgen.shards.PairLabel) carries the pair's labels at the
training resolution, the two left images resized to it, the interval's IMU
resampled to a fixed count (both ends included) and the ground-truth
relative pose when the dataset has one. A shard's figures (:class:`ShardStats`,
kept in the manifest) add up its records, scored against the exact flow where
the reader has synthetic truth; its metadata is :func:`shard_info`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING

import cv2
import numpy as np

from labelgen import __version__
from labelgen.config import RunConfig
from labelgen.core import se3
from labelgen.core.configtree import to_dict
from labelgen.core.geometry import relative_pose
from labelgen.pipeline import PairResult
from labelgen.readers.base import ImuSamples, StereoFrame
from labelgen.report.flow_truth import FlowScore, label_truth, score_labels
from labelgen.shards import SCHEMA_VERSION, PairLabel, ShardInfo
from labelgen.shards.codec import to_float16
from labelgen.stages.flow import resize_labels
from labelgen.stages.gate import reason_code

if TYPE_CHECKING:
    from labelgen.run.jobs import PieceResult


def training_K(K: np.ndarray, size: tuple[int, int], train: tuple[int, int]) -> np.ndarray:
    """Intrinsics after resizing (w, h) -> (w', h') with pixel centres at integer coordinates."""
    sx, sy = train[0] / size[0], train[1] / size[1]
    out = K.astype(np.float64).copy()
    out[0, 0], out[1, 1] = K[0, 0] * sx, K[1, 1] * sy
    out[0, 2], out[1, 2] = (K[0, 2] + 0.5) * sx - 0.5, (K[1, 2] + 0.5) * sy - 0.5
    return out


def resample_imu(imu: ImuSamples, count: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """count samples on a uniform grid from the first to the last timestamp, linearly interpolated.

    An invalid interval (a gap) gets NaN readings: nothing is invented across a gap.
    """
    t = np.linspace(imu.t_ns[0], imu.t_ns[-1], count).round().astype(np.int64)
    if not imu.valid or len(imu) < 2:
        return t, np.full((count, 3), np.nan), np.full((count, 3), np.nan)
    rel, src = (t - imu.t_ns[0]).astype(np.float64), (imu.t_ns - imu.t_ns[0]).astype(np.float64)
    gyro = np.stack([np.interp(rel, src, imu.gyro[:, k]) for k in range(3)], axis=1)
    accel = np.stack([np.interp(rel, src, imu.accel[:, k]) for k in range(3)], axis=1)
    return t, gyro, accel


def to_record(
    prev: StereoFrame, cur: StereoFrame, res: PairResult, cfg: RunConfig, image_prev: np.ndarray | None = None
) -> PairLabel:
    """The shard record of the pair (prev, cur). image_prev: prev's left image at the training resolution
    when the caller has it already (the pair before's image_cur), else resized here."""
    size = (cfg.labels.flow.width, cfg.labels.flow.height)
    if image_prev is None:
        image_prev = cv2.resize(prev.left, size, interpolation=cv2.INTER_AREA)
    imu = (None, None, None) if cur.imu is None else resample_imu(cur.imu, cfg.imu_samples)
    gt = None
    if prev.T_world_cam is not None and cur.T_world_cam is not None:
        gt = relative_pose(prev.T_world_cam, cur.T_world_cam)
    return PairLabel(
        dataset=cur.dataset,
        sequence=cur.sequence,
        index_prev=prev.index,
        index_cur=cur.index,
        t_prev_ns=prev.t_ns,
        t_cur_ns=cur.t_ns,
        T_prev_cur=res.T_prev_cur,
        se3=res.se3,
        valid_pair=res.valid_pair,
        reject_reason=res.reject_reason,
        fitness=res.registration.fitness,
        inlier_rmse=res.registration.inlier_rmse,
        inliers=res.registration.inliers,
        flow=to_float16(res.flow),
        valid=res.valid,
        dynamic=res.dynamic,
        image_prev=image_prev,
        image_cur=cv2.resize(cur.left, size, interpolation=cv2.INTER_AREA),
        imu_t_ns=imu[0],
        imu_gyro=imu[1],
        imu_accel=imu[2],
        imu_valid=None if cur.imu is None else cur.imu.valid,
        T_cam_imu=cur.T_cam_imu,
        gt_T_prev_cur=gt,
    )


@dataclass
class ShardStats:
    """Per-shard figures kept in the manifest so summaries need not reread shards."""

    pairs: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    fitness_sum: float = 0.0
    coverage_sum: float = 0.0
    se3: list[list[float]] = field(default_factory=list)  # per pair, label
    gt_se3: list[list[float] | None] = field(default_factory=list)  # per pair, ground truth
    epe_sum: float = 0.0
    epe_pairs: int = 0
    truth: dict = field(default_factory=dict)  # report.flow_truth.FlowScore counts, empty without truth

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> ShardStats:
        return cls(**data)

    def add(self, record: PairLabel, epe: float | None, score: FlowScore | None = None) -> None:
        self.pairs += 1
        if not record.valid_pair:
            code = reason_code(record.reject_reason)
            self.rejected[code] = self.rejected.get(code, 0) + 1
        self.fitness_sum += record.fitness
        self.coverage_sum += float(record.valid.mean())
        self.se3.append([float(x) for x in record.se3])
        gt = record.gt_T_prev_cur
        self.gt_se3.append(None if gt is None else [float(x) for x in se3.log(gt)])
        if epe is not None and np.isfinite(epe):
            self.epe_sum += epe
            self.epe_pairs += 1
        if score is not None:
            self.truth = FlowScore(**self.truth).add(score).to_dict()


def against_truth(reader, record: PairLabel, res: PairResult) -> tuple:
    """(static-pixel EPE, FlowScore) of the labels against exact synthetic flow at the training
    resolution; (None, None) without truth."""
    if reader.truth is None:
        return None, None
    gt = reader.truth(record.index_prev)
    size = (res.flow.shape[1], res.flow.shape[0])
    truth = label_truth(gt.depth, gt.flow, gt.dynamic, reader.K, record.gt_T_prev_cur, size)
    return _flow_epe(gt, res), score_labels(res.flow, res.valid & res.valid_pair, truth)


def _flow_epe(gt, res: PairResult) -> float | None:
    """Static-pixel EPE against exact synthetic flow at the training resolution."""
    static = np.isfinite(gt.depth) & ~gt.dynamic & np.isfinite(gt.flow).all(-1)
    g_flow, g_valid, _ = resize_labels(np.nan_to_num(gt.flow), static, gt.dynamic, res.flow.shape[1], res.flow.shape[0])
    both = g_valid & res.valid
    return float(np.linalg.norm(res.flow - g_flow, axis=-1)[both].mean()) if both.any() else None


def shard_stats(*pieces: PieceResult) -> ShardStats:
    """The figures of a shard from the records of its pieces, added in pair order."""
    stats = ShardStats()
    for piece in pieces:
        for record, truth in zip(piece.records, piece.truth, strict=True):
            stats.add(record, *truth)
    return stats


def shard_info(
    reader, cfg: RunConfig, first: int, last: int, records: int, pose: list | None, source: str | None = None
) -> ShardInfo:
    """The metadata of a shard of pairs first..last of the reader's sequence; pose: its start_pose, from
    source (ShardInfo.start_pose_source)."""
    size = reader.image_size
    train = (cfg.labels.flow.width, cfg.labels.flow.height)
    return ShardInfo(
        schema_version=SCHEMA_VERSION,
        code_version=__version__,
        config=to_dict(cfg),
        calibration={
            "K": training_K(reader.K, size, train).tolist(),
            "baseline": reader.baseline,
            "source_size": list(size),
            "training_size": list(train),
        },
        dataset=reader.dataset,
        sequence=reader.sequence,
        first=first,
        last=last,
        records=records,
        format=cfg.format,
        start_pose=pose,
        start_pose_source=source,
    )
