"""Turn pipeline results into shard records, and label one shard or a pair range of it (a piece).

A record (labelgen.shards.PairLabel) carries the pair's labels at the
training resolution, the two left images resized to it, the interval's IMU
resampled to a fixed count (both ends included) and the ground-truth
relative pose when the dataset has one.

A worker labels a :class:`PieceJob` and hands a :class:`PieceResult` back: the encoded shard when the
piece is the whole shard, its records otherwise. It never writes files; the run's driver does
(labelgen.run). A shard's start_pose (ShardInfo) is the ground truth of its first frame where the
dataset has it, the identity for the sequence's first shard; otherwise the worker leaves it None and
the driver, which sees the shards of a sequence in order, sets it from the label poses before it.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from labelgen import __version__
from labelgen.config import RunConfig
from labelgen.core import se3
from labelgen.core.configtree import to_dict
from labelgen.core.geometry import relative_pose
from labelgen.errors import LabelgenError
from labelgen.flow_truth import FlowScore, label_truth, score_labels
from labelgen.pipeline import PairResult, accepted_motion, label_sequence
from labelgen.readers import open_sequence
from labelgen.readers.base import ImuSamples, StereoFrame
from labelgen.readers.synthetic import SyntheticReader
from labelgen.shards import SCHEMA_VERSION, PairLabel, ShardInfo, encode_shard, pre_encode
from labelgen.shards.api import write_atomically
from labelgen.shards.codec import to_float16
from labelgen.stages.flow import resize_labels
from labelgen.stages.gate import reason_code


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
    truth: dict = field(default_factory=dict)  # labelgen.flow_truth.FlowScore counts, empty without truth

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


def _against_truth(reader, record: PairLabel, res: PairResult) -> tuple:
    """(static-pixel EPE, FlowScore) of the labels against exact synthetic flow at the training
    resolution; (None, None) without truth."""
    if not isinstance(reader, SyntheticReader):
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


def start_pose(reader, frame: StereoFrame) -> tuple[list | None, str | None]:
    """(ShardInfo.start_pose, start_pose_source) of a shard whose first frame is this loaded one: its
    ground-truth pose in the camera frame of the sequence's frame 0; without ground truth of either frame
    the identity for frame 0 itself (its pose by definition, chained from no label) and (None, None) for
    any other frame (the driver chains the labels before it, labelgen.run)."""
    origin = frame.T_world_cam if frame.index == 0 else reader[0].T_world_cam
    if frame.T_world_cam is not None and origin is not None:
        return relative_pose(origin, frame.T_world_cam).tolist(), "ground_truth"
    return (np.eye(4).tolist(), "labels") if frame.index == 0 else (None, None)


@dataclass(frozen=True)
class ShardJob:
    """One shard to make: pairs (k-1, k) for first <= k <= last of one sequence."""

    dataset: str
    root: str
    sequence: str
    reader_options: dict
    first: int
    last: int
    path: Path

    @property
    def name(self) -> str:
        return self.path.name


@dataclass(frozen=True, eq=False)
class PieceJob:
    """Pairs first..last of one shard: the whole shard, or a pair range of it that the run's driver
    assembles with the others in order (labelgen.pieces).

    The labelling starts warmup pairs before first, from the motion state previous_T (the accepted
    motion before that pair, None as at the shard's first pair): warm-up pairs make no records, they
    only bring the chain of accepted motions up to first. redo: a range labelled again from the
    shard's exact state (its pairs were counted by the progress report already).
    """

    shard: ShardJob
    first: int
    last: int
    warmup: int = 0
    previous_T: np.ndarray | None = None
    redo: bool = False

    @property
    def pairs(self) -> int:
        return self.last - self.first + 1

    @property
    def whole_shard(self) -> bool:
        """Labelled exactly as the shard itself: from its first pair, without a state, to its last."""
        shard = self.shard
        return self.previous_T is None and (self.first, self.last, self.warmup) == (shard.first, shard.last, 0)


@dataclass(eq=False)
class PieceResult:
    """What a labelled piece hands back to the driver (which alone writes files).

    start_state: the accepted motion (4, 4) before pair first as this piece's own chain reached it
    (None: none). A whole shard comes back encoded: payload holds the shard's bytes (from info.start_pose,
    the origin where that is None) and stats its figures; any other piece brings its records, their
    (flow EPE, FlowScore) against synthetic truth ((None, None) without it) and the shard metadata of its
    range, and with MCAP their chunks compressed already (shards.pre_encode), so that the driver only
    places them. steps: T_prev_cur (4, 4) of its records, for the driver's chain of start poses.
    code_version: the labelgen version of the process that labelled it. seconds: per record, the seconds
    of each stage of its pair (pair_seconds), with the piece's encoding shared out over its records.
    """

    piece: PieceJob
    start_state: np.ndarray | None
    info: ShardInfo
    records: list[PairLabel] = field(default_factory=list)
    truth: list[tuple[float | None, FlowScore | None]] = field(default_factory=list)
    payload: bytes | None = None
    stats: ShardStats | None = None
    steps: list[np.ndarray] = field(default_factory=list)
    chunks: list | None = None
    code_version: str = __version__
    seconds: list[dict[str, float]] = field(default_factory=list)


def label_piece(piece: PieceJob, cfg: RunConfig, tick=None) -> PieceResult:
    """Label the piece's pairs (after its warm-up); tick() after each record. A whole shard is encoded."""
    job = piece.shard
    reader = open_sequence(job.dataset, job.root, job.sequence, **job.reader_options, colour=cfg.colour)
    start = piece.first - 1 - piece.warmup
    state, start_state, records, truth, (pose, source) = piece.previous_T, None, [], [], (None, None)
    seconds = []
    pairs = label_sequence(reader, cfg.labels, start, piece.last + 1, previous_T=state, labels_from=piece.first)
    for prev, cur, res in pairs:
        if cur.index == piece.first:
            start_state = state
            if piece.first == job.first:  # only the shard's first piece gives the shard's metadata
                pose, source = start_pose(reader, prev)
        state = accepted_motion(state, res)
        if cur.index < piece.first:  # a warm-up pair
            continue
        began = time.perf_counter()
        # the pair before's resized image_cur is this pair's image_prev (records follow each other)
        image_prev = records[-1].image_cur if records and records[-1].index_cur == prev.index else None
        record = to_record(prev, cur, res, cfg, image_prev)
        records.append(record)
        truth.append(_against_truth(reader, record, res))
        seconds.append(pair_seconds(res, time.perf_counter() - began))
        if tick is not None and not piece.redo:  # a redone piece's pairs were counted the first time
            tick()
    info = shard_info(reader, cfg, piece.first, piece.last, len(records), pose, source)
    result = PieceResult(piece, start_state, info, records, truth, steps=[r.T_prev_cur for r in records])
    began = time.perf_counter()
    if piece.whole_shard:
        result.payload, result.stats = encode_shard(records, info, cfg.format, cfg.image_codec), shard_stats(result)
        result.records, result.truth = [], []
    else:
        result.chunks = pre_encode(records, info, cfg.format, cfg.image_codec, job.first)
    result.seconds = share_out(seconds, "shard", time.perf_counter() - began)
    return result


# The stages of a pair as the labelling summary names them, in pipeline order (labelgen.look.format_timing)
STAGES = ("read", "disparity", "depth + cloud", "tracking + PnP", "ICP + gate", "flow", "record", "shard")


def pair_seconds(res: PairResult, record: float) -> dict[str, float]:
    """The seconds of each of STAGES but 'shard' for one labelled pair: the pipeline's steps
    (PairResult.seconds), its registration split into the initial guess and ICP with the gate's scoring
    (RegistrationResult.seconds), and record: making the pair's shard record (and scoring it against
    synthetic truth where there is some)."""
    steps = res.seconds
    icp = min(res.registration.seconds, steps["registration"])
    return {
        "read": steps["read"],
        "disparity": steps["disparity"],
        "depth + cloud": steps["depth"],
        "tracking + PnP": steps["registration"] - icp,
        "ICP + gate": icp,
        "flow": steps["flow"],
        "record": record,
    }


def share_out(seconds: list[dict[str, float]], stage: str, total: float) -> list[dict[str, float]]:
    """seconds (one dict per record) with an equal share of total added to each record's stage: time
    spent on the records together (encoding a shard or a piece of it, writing it)."""
    share = total / max(len(seconds), 1)
    return [s | {stage: s.get(stage, 0.0) + share} for s in seconds]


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


def write_payload(path: Path, payload: bytes) -> None:
    """Write a shard's bytes atomically; LabelgenError naming the shard when the system refuses."""
    try:
        write_atomically(path, lambda f: f.write(payload))
    except OSError as exc:  # a full disk, a file size limit, a folder made read-only meanwhile
        raise LabelgenError(f"cannot write the shard ({exc.strerror or exc}); no partial file is left", path) from None
