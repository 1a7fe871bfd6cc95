"""Trajectory metrics, numpy only: the KITTI devkit's t_rel / r_rel, evo's APE and RPE, pose files.

KITTI devkit: a faithful port of ``evaluate_odometry.cpp``: segment lengths
100..800 m starting every 10 frames, distances along the GROUND TRUTH, the
segment error E = inv(inv(est[f]) est[l]) (inv(gt[f]) gt[l]), and means
pooled over all segments; plus its per-length and per-speed plot data.
Poses are (N, 4, 4) T_world_cam.

Like the devkit, poses are inverted with a general matrix inverse, not the
rigid R^T shortcut: pose files are printed to ~9 digits and are not exactly
orthonormal, and the rotation error of near-identity segments (acos of a
trace close to 3) is sensitive to it. On ORB-SLAM2 / KITTI 00 the general
inverse gives the devkit's r_rel 0.253352 deg/100 m to 1e-4; the rigid
shortcut gives 0.25356.

evo (``evo_ape`` / ``evo_rpe``): Umeyama SE(3) / Sim(3) alignment of the
estimate's positions onto the ground truth, the APE translation error, and
the RPE E = inv(inv(gt_i) gt_j) (inv(est_i) est_j) over pairs picked by
frame step or travelled path, with evo's rigid inverses and its statistics.

Pose files: KITTI (12 numbers per line) and TUM (t x y z qx qy qz qw) are read
by the dataset readers after a line-by-line check here that names the file
and line of a malformed row; TUM pairs are associated by timestamp as evo does.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from labelgen.errors import DatasetError, LabelgenError
from labelgen.geometry import inv_T, linear, relative_pose

LENGTHS = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)  # m
STEP = 10  # frames between segment starts


@dataclass(frozen=True)
class SegmentErrors:
    """One row per evaluated segment: first frame, length (m), rotation error (rad/m),
    translation error (m/m) and speed (m/s at the devkit's 10 Hz)."""

    first: np.ndarray
    length: np.ndarray
    r_err: np.ndarray
    t_err: np.ndarray
    speed: np.ndarray

    def __len__(self) -> int:
        return len(self.first)

    @property
    def t_rel(self) -> float:
        """Mean translational error over all segments, percent."""
        return float(100.0 * self.t_err.mean()) if len(self) else float("nan")

    @property
    def r_rel(self) -> float:
        """Mean rotational error over all segments, degrees per 100 m."""
        return float(np.degrees(self.r_err.mean()) * 100.0) if len(self) else float("nan")


def trajectory_distances(poses: np.ndarray) -> np.ndarray:
    """(N,) cumulative path length (m) along the camera centres."""
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def kitti_segment_errors(gt: np.ndarray, est: np.ndarray, dtype=np.float64) -> SegmentErrors:
    """Devkit segment errors of est against gt, both (N, 4, 4) with the same N, computed in dtype."""
    if gt.shape != est.shape or gt.ndim != 3 or gt.shape[1:] != (4, 4):
        raise ValueError(f"expected two (N, 4, 4) pose arrays of equal N, found {gt.shape} and {est.shape}")
    gt, est = gt.astype(dtype), est.astype(dtype)
    dist = trajectory_distances(gt)
    rows = []
    for first in range(0, len(gt), STEP):
        for length in LENGTHS:
            beyond = np.flatnonzero(dist[first:] > dist[first] + length)
            if not len(beyond):
                continue
            last = first + int(beyond[0])
            E = np.linalg.inv(np.linalg.inv(est[first]) @ est[last]) @ (np.linalg.inv(gt[first]) @ gt[last])
            cos = np.clip(dtype(0.5) * (E[0, 0] + E[1, 1] + E[2, 2] - dtype(1.0)), -1.0, 1.0)
            speed = length / (0.1 * (last - first + 1))
            rows.append((first, length, np.arccos(cos) / length, np.linalg.norm(E[:3, 3]) / length, speed))
    data = np.array(rows, dtype=np.float64).reshape(-1, 5)
    return SegmentErrors(data[:, 0].astype(np.int64), data[:, 1], data[:, 2], data[:, 3], data[:, 4])


def chain(relative: np.ndarray, first: np.ndarray | None = None) -> np.ndarray:
    """Integrate relative poses T_{k-1,k} (M, 4, 4) into (M + 1, 4, 4) absolute poses from `first` (identity)."""
    poses = np.empty((len(relative) + 1, 4, 4))
    poses[0] = np.eye(4) if first is None else first
    for k, T in enumerate(relative):
        poses[k + 1] = poses[k] @ T
    return poses


class MetricsError(LabelgenError):
    """Two trajectories cannot be compared: no common timestamps, unequal lengths, degenerate alignment."""


# ---------------------------------------------------------------- devkit breakdowns (the tl/rl and ts/rs plot data)

SPEEDS = tuple(float(s) for s in range(2, 25, 2))  # m/s: the devkit's speed bin centres, 2..24
MIN_BIN_COUNT = 3  # the devkit leaves out bins with fewer segments ("num > 2.5")


@dataclass(frozen=True)
class BinnedErrors:
    """Devkit errors per bin: centre (B,) in m (lengths) or m/s (speeds), mean t_rel (B,) in percent,
    mean r_rel (B,) in deg/100 m, and count (B,) int64; the means are nan where count < MIN_BIN_COUNT."""

    centre: np.ndarray
    t_rel: np.ndarray
    r_rel: np.ndarray
    count: np.ndarray


def _binned(values: np.ndarray, errors: SegmentErrors, centres: tuple, half_width: float) -> BinnedErrors:
    """Means over the segments with |value - centre| < half_width, as the devkit's saveErrorPlots."""
    inside = np.abs(values[None, :] - np.asarray(centres)[:, None]) < half_width  # (B, segments)
    count = inside.sum(axis=1)
    enough = count >= MIN_BIN_COUNT
    divisor = np.maximum(count, 1)
    t_err = np.where(enough, (inside * errors.t_err).sum(axis=1) / divisor, np.nan)
    r_err = np.where(enough, (inside * errors.r_err).sum(axis=1) / divisor, np.nan)
    return BinnedErrors(np.asarray(centres, dtype=np.float64), 100.0 * t_err, np.degrees(r_err) * 100.0, count)


def errors_by_length(errors: SegmentErrors) -> BinnedErrors:
    """Mean errors per segment length 100..800 m (the devkit's tl/rl data: |length - L| < 1 m)."""
    return _binned(errors.length, errors, LENGTHS, 1.0)


def errors_by_speed(errors: SegmentErrors) -> BinnedErrors:
    """Mean errors per speed 2..24 m/s (the devkit's ts/rs data: |speed - v| < 2 m/s, so bins overlap).

    The speeds are the devkit's length / (0.1 s x frames): they assume 10 Hz poses.
    """
    return _binned(errors.speed, errors, SPEEDS, 2.0)


def concat_segment_errors(per_sequence: list[SegmentErrors]) -> SegmentErrors:
    """The segments of several sequences as one SegmentErrors (the devkit's total_err)."""
    if not per_sequence:
        raise ValueError("expected the SegmentErrors of at least one sequence, found none")
    fields = ("first", "length", "r_err", "t_err", "speed")
    return SegmentErrors(*(np.concatenate([getattr(e, f) for e in per_sequence]) for f in fields))


@dataclass(frozen=True)
class CombinedErrors:
    """Devkit figures over several sequences, two ways.

    pooled_*: the devkit's summary, the mean over all segments of all sequences (long
    sequences weigh more). sequence_mean_*: the mean of the per-sequence t_rel / r_rel over
    the sequences that have at least one segment (their number: sequences_with_segments).
    """

    pooled_t_rel: float  # percent
    pooled_r_rel: float  # deg / 100 m
    pooled_segments: int
    sequence_mean_t_rel: float  # percent
    sequence_mean_r_rel: float  # deg / 100 m
    sequences_with_segments: int


def combine_sequences(per_sequence: list[SegmentErrors]) -> CombinedErrors:
    """Pooled and per-sequence-averaged devkit errors of several sequences."""
    pooled = concat_segment_errors(per_sequence)
    evaluated = [e for e in per_sequence if len(e)]
    t_rels, r_rels = [e.t_rel for e in evaluated], [e.r_rel for e in evaluated]
    return CombinedErrors(
        pooled.t_rel,
        pooled.r_rel,
        len(pooled),
        float(np.mean(t_rels)) if evaluated else float("nan"),
        float(np.mean(r_rels)) if evaluated else float("nan"),
        len(evaluated),
    )


# ---------------------------------------------------------------- alignment and statistics


@dataclass(frozen=True)
class Similarity:
    """x_target = scale * R @ x_source + t; R (3, 3), t (3,) in m, scale 1.0 for SE(3)."""

    R: np.ndarray
    t: np.ndarray
    scale: float

    def apply_points(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) points in the source frame -> (N, 3) in the target frame."""
        return self.scale * linear(self.R, points) + self.t

    def apply_poses(self, poses: np.ndarray) -> np.ndarray:
        """(N, 4, 4) poses into the target frame as evo moves them: R @ R_i, scale R p_i + t (stays rigid)."""
        out = poses.copy()
        out[:, :3, :3] = self.R @ poses[:, :3, :3]
        out[:, :3, 3] = self.apply_points(poses[:, :3, 3])
        return out


IDENTITY = Similarity(np.eye(3), np.zeros(3), 1.0)


def umeyama(source: np.ndarray, target: np.ndarray, with_scale: bool = False) -> Similarity:
    """Least-squares similarity taking (N, 3) source points onto (N, 3) target points.

    Umeyama, PAMI 1991: means (eqs. 34-35), variance of the source (36),
    covariance Sigma = sum (y - mu_y)(x - mu_x)^T / N (38) = U D V^T, S = diag(1, 1, -1)
    when det(U) det(V) < 0 (43), R = U S V^T (40), scale tr(D S) / sigma_x^2 (42),
    t = mu_y - scale R mu_x (41).
    """
    mu_x, mu_y = source.mean(axis=0), target.mean(axis=0)
    dx, dy = source - mu_x, target - mu_y
    U, d, Vt = np.linalg.svd(dy.T @ dx / len(source))  # d: the diagonal of D
    if np.count_nonzero(d > np.finfo(np.float64).eps) < 2:
        raise MetricsError(f"cannot align {len(source)} positions: they lie on one point or one line")
    S = np.diag([1.0, 1.0, -1.0 if np.linalg.det(U) * np.linalg.det(Vt) < 0 else 1.0])
    R = U @ S @ Vt
    scale = float(np.trace(np.diag(d) @ S) / np.mean(np.sum(dx**2, axis=1))) if with_scale else 1.0
    return Similarity(R, mu_y - scale * R @ mu_x, scale)


ALIGNMENTS = ("se3", "sim3", "none")


def alignment(gt: np.ndarray, est: np.ndarray, method: str) -> Similarity:
    """The transform taking est (N, 4, 4) onto gt (N, 4, 4) positions: 'se3', 'sim3' (with scale) or 'none'."""
    if method not in ALIGNMENTS:
        raise MetricsError(f"unknown alignment '{method}'; expected one of {', '.join(ALIGNMENTS)}")
    if method == "none":
        return IDENTITY
    return umeyama(est[:, :3, 3], gt[:, :3, 3], with_scale=method == "sim3")


@dataclass(frozen=True)
class ErrorStats:
    """evo's statistics of an error array: rmse, mean, median, std (population), min, max, sse; count."""

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    sse: float
    count: int

    @classmethod
    def of(cls, errors: np.ndarray) -> ErrorStats:
        """Statistics of (K,) errors; all nan when K == 0."""
        if not len(errors):
            return cls(*[float("nan")] * 7, count=0)
        sse = float(np.sum(errors**2))
        figures = (np.sqrt(sse / len(errors)), errors.mean(), np.median(errors), errors.std(), errors.min())
        return cls(*(float(x) for x in figures), float(errors.max()), sse, len(errors))


# ---------------------------------------------------------------- APE and RPE


@dataclass(frozen=True)
class Ape:
    """Absolute position error after alignment: errors (N,) in m, and the alignment applied to est."""

    errors: np.ndarray
    alignment: Similarity

    @property
    def stats(self) -> ErrorStats:
        return ErrorStats.of(self.errors)


def ape(gt: np.ndarray, est: np.ndarray, align: str = "se3") -> Ape:
    """evo_ape's translation part: |p_gt - p_est'| per pose, est' = est aligned onto gt (see alignment)."""
    transform = alignment(gt, est, align)
    return Ape(np.linalg.norm(transform.apply_points(est[:, :3, 3]) - gt[:, :3, 3], axis=1), transform)


RPE_UNITS = ("frames", "m")


def pairs_by_frames(n: int, delta: int) -> np.ndarray:
    """evo's consecutive pairs every delta frames (filter_pairs_by_index): (P, 2) (0, d), (d, 2d), ..."""
    ids = np.arange(0, n, delta)
    return np.column_stack([ids[:-1], ids[1:]]).astype(np.int64)


def pairs_by_path(poses: np.ndarray, delta: float, start_at_first_pose: bool = False) -> np.ndarray:
    """evo's consecutive pairs by travelled path (filter_pairs_by_path, all_pairs=False), (P, 2).

    The path is summed from pose 0; each pose where it reaches delta (m) becomes a pair
    end and restarts the sum from zero. evo uses these poses only, so its first pair
    starts at the first of them and the stretch from pose 0 is left out; with
    start_at_first_pose pose 0 is a pair start too, giving one more pair.
    """
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)  # (N - 1,) m
    ids, travelled = ([0] if start_at_first_pose else []), 0.0
    for i, step in enumerate(steps, start=1):
        travelled += step
        if travelled >= delta:
            ids.append(i)
            travelled = 0.0
    return np.array(list(zip(ids[:-1], ids[1:], strict=True)), dtype=np.int64).reshape(-1, 2)


@dataclass(frozen=True)
class Rpe:
    """Relative pose error: pairs (P, 2) of pose indices (i, j) and translation errors (P,) in m."""

    pairs: np.ndarray
    errors: np.ndarray

    @property
    def stats(self) -> ErrorStats:
        return ErrorStats.of(self.errors)


def relative_errors(gt: np.ndarray, est: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """|t(E)| (P,) m for E = inv(inv(gt_i) gt_j) (inv(est_i) est_j) (evo's RPE.rpe_base, rigid inverses)."""
    i, j = pairs[:, 0], pairs[:, 1]
    E = inv_T(relative_pose(gt[i], gt[j])) @ relative_pose(est[i], est[j])  # (P, 4, 4)
    return np.linalg.norm(E[:, :3, 3], axis=1)


def rpe(gt: np.ndarray, est: np.ndarray, delta: float, unit: str = "frames", start_at_first_pose: bool = False) -> Rpe:
    """evo_rpe's translation part over consecutive pairs delta frames or delta m apart (path of est, as evo).

    gt, est: (N, 4, 4) T_world_cam of the same frames. start_at_first_pose: see pairs_by_path.
    """
    if unit not in RPE_UNITS:
        raise MetricsError(f"unknown RPE unit '{unit}'; expected one of {', '.join(RPE_UNITS)}")
    if unit == "frames":
        if delta < 1 or delta != int(delta):
            raise MetricsError(f"an RPE delta in frames must be a whole number >= 1, found {delta}")
        pairs = pairs_by_frames(len(est), int(delta))
    else:
        if not delta > 0:
            raise MetricsError(f"an RPE delta in metres must be positive, found {delta}")
        pairs = pairs_by_path(est, delta, start_at_first_pose)
    return Rpe(pairs, relative_errors(gt, est, pairs))


# ---------------------------------------------------------------- pose files


@dataclass(frozen=True)
class Trajectory:
    """Poses read from a file: poses (N, 4, 4) T_world_cam, t_ns (N,) int64 (None for KITTI files), path."""

    poses: np.ndarray
    t_ns: np.ndarray | None
    path: Path


def _data_lines(path: Path, columns: str) -> list[int]:
    """Line numbers (1-based) of the data rows, after checking each holds the named columns as finite numbers.

    Blank lines and lines starting with '#' are skipped.
    """
    if not path.is_file():
        raise DatasetError("trajectory file is missing", path)
    names, lines = columns.split(), []
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        if len(fields) != len(names):
            raise DatasetError(f"line {n}: expected {len(names)} numbers '{columns}', found {len(fields)}", path)
        for name, text in zip(names, fields, strict=True):
            if not _is_finite_number(text):
                raise DatasetError(f"line {n}: expected a number for {name}, found '{text}'", path)
        lines.append(n)
    if not lines:
        raise DatasetError(f"no poses: expected rows of '{columns}'", path)
    return lines


def _is_finite_number(text: str) -> bool:
    try:
        return bool(np.isfinite(float(text)))
    except ValueError:
        return False


def read_kitti_trajectory(path: Path) -> Trajectory:
    """KITTI pose file (row-major 3x4 T_world_cam, 12 numbers per line); malformed lines raise naming the line."""
    from labelgen.readers.kitti import read_kitti_poses

    path = Path(path)
    _data_lines(path, "r11 r12 r13 tx r21 r22 r23 ty r31 r32 r33 tz")
    return Trajectory(read_kitti_poses(path), None, path)


def read_tum_trajectory(path: Path) -> Trajectory:
    """TUM trajectory 't_s tx ty tz qx qy qz qw' with strictly increasing times; errors name the line."""
    from labelgen.readers.euroc import read_tum_trajectory as read_tum_rows

    path = Path(path)
    lines = _data_lines(path, "t_s tx ty tz qx qy qz qw")
    t_ns, poses = read_tum_rows(path)
    late = np.flatnonzero(np.diff(t_ns) <= 0)
    if len(late):
        raise DatasetError(f"line {lines[late[0] + 1]}: times must increase strictly", path)
    return Trajectory(poses, t_ns, path)


TRAJECTORY_READERS = {"kitti": read_kitti_trajectory, "tum": read_tum_trajectory}


def read_trajectory(path: Path, fmt: str) -> Trajectory:
    """A pose file in the named format ('kitti' or 'tum')."""
    if fmt not in TRAJECTORY_READERS:
        raise DatasetError(f"unknown trajectory format '{fmt}'; expected one of {', '.join(TRAJECTORY_READERS)}")
    return TRAJECTORY_READERS[fmt](Path(path))


def write_kitti(path: Path, poses: np.ndarray) -> None:
    """(N, 4, 4) T_world_cam as a KITTI pose file: the top 3x4 of each pose, row-major, on one line."""
    np.savetxt(path, poses[:, :3, :].reshape(len(poses), 12), fmt="%.9e")


def write_tum(path: Path, t_ns: np.ndarray, poses: np.ndarray) -> None:
    """(N,) int64 ns times and (N, 4, 4) T_world_cam as TUM 't_s tx ty tz qx qy qz qw', times exact to the ns."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(poses[:, :3, :3]).as_quat()  # (N, 4) x y z w
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for t, T, qi in zip(t_ns, poses, q, strict=True):
        stamp = f"{t // 1_000_000_000}.{t % 1_000_000_000:09d}"  # exact ns, no float rounding
        lines.append(stamp + " " + " ".join(f"{x:.9f}" for x in (*T[:3, 3], *qi)))
    Path(path).write_text("\n".join(lines) + "\n")


# ---------------------------------------------------------------- association


def _nearest(query: np.ndarray, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each query (Q,) the index of the nearest of the increasing keys (K,), and |difference|; ties go left."""
    right = np.clip(np.searchsorted(keys, query), 0, len(keys) - 1)
    left = np.maximum(right - 1, 0)
    use_left = np.abs(query - keys[left]) <= np.abs(keys[right] - query)
    index = np.where(use_left, left, right)
    return index, np.abs(keys[index] - query)


def associate(t_ref_ns: np.ndarray, t_est_ns: np.ndarray, max_diff_s: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Indices (i_ref, i_est) of matched poses, as evo's sync.associate_trajectories (no time offset).

    Each time of the shorter list takes the nearest time of the longer one when they are
    at most max_diff_s apart; each kept time of the longer list then takes its nearest
    time of the shorter one. Both time arrays: (N,) int64 ns, strictly increasing.
    """
    max_diff_ns = round(max_diff_s * 1e9)
    est_longer = len(t_est_ns) > len(t_ref_ns)
    short, long = (t_ref_ns, t_est_ns) if est_longer else (t_est_ns, t_ref_ns)
    in_long, diff = _nearest(short, long)
    in_long = in_long[diff <= max_diff_ns]
    in_short, _ = _nearest(long[in_long], short)
    return (in_short, in_long) if est_longer else (in_long, in_short)


def matched_poses(gt: Trajectory, est: Trajectory, max_diff_s: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """(M, 4, 4) gt and est poses of the same frames: associated by time, else one pose per line of each file."""
    if gt.t_ns is not None and est.t_ns is not None:
        i_gt, i_est = associate(gt.t_ns, est.t_ns, max_diff_s)
        if not len(i_gt):
            raise MetricsError(f"no time in {est.path} is within {max_diff_s} s of a time in {gt.path}")
        return gt.poses[i_gt], est.poses[i_est]
    if len(gt.poses) != len(est.poses):
        raise MetricsError(
            f"{gt.path} has {len(gt.poses)} poses and {est.path} {len(est.poses)}: without timestamps "
            "the files must hold one pose per frame each (use TUM files to associate by time)"
        )
    return gt.poses, est.poses


# ---------------------------------------------------------------- one evaluation, as printed by ``trainer metrics``

DEFAULT_RPE = ((1.0, "frames"), (10.0, "m"))


def _number(x: float) -> float | None:
    """A JSON-safe float: None for nan."""
    return None if np.isnan(x) else float(x)


def _bins(binned: BinnedErrors, centre_name: str) -> list[dict]:
    rows = zip(binned.centre, binned.t_rel, binned.r_rel, binned.count, strict=True)
    keys = (centre_name, "t_rel_percent", "r_rel_deg_per_100m")
    return [{**dict(zip(keys, map(_number, (c, t, r)), strict=True)), "segments": int(n)} for c, t, r, n in rows]


def _devkit_figures(segments: SegmentErrors) -> dict:
    return {
        "t_rel_percent": _number(segments.t_rel),
        "r_rel_deg_per_100m": _number(segments.r_rel),
        "segments": len(segments),
        "by_length": _bins(errors_by_length(segments), "length_m"),
        "by_speed": _bins(errors_by_speed(segments), "speed_m_s"),
    }


def _stats_dict(stats: ErrorStats) -> dict:
    return {k: (v if k == "count" else _number(v)) for k, v in vars(stats).items()}


def evaluate(
    gt: Trajectory, est: Trajectory, align: str = "se3", rpe_deltas=DEFAULT_RPE, max_diff_s: float = 0.01
) -> dict:
    """Devkit t_rel / r_rel with its per-length and per-speed data, APE and RPE of est against gt, as a JSON-able dict.

    The poses are matched first (matched_poses). The devkit runs on the unaligned poses;
    APE and RPE on est aligned onto gt with `align` (evo_ape / evo_rpe with --align, and
    --correct_scale for sim3). rpe_deltas: (delta, unit) pairs, unit 'frames' or 'm'.
    Statistics are in m; nan values become None.
    """
    gt_poses, est_poses = matched_poses(gt, est, max_diff_s)
    absolute = ape(gt_poses, est_poses, align)
    aligned = absolute.alignment.apply_poses(est_poses)
    relative = [(d, u, rpe(gt_poses, aligned, d, u)) for d, u in rpe_deltas]
    return {
        "gt": str(gt.path),
        "est": str(est.path),
        "poses": len(gt_poses),
        "matched_by_time": gt.t_ns is not None and est.t_ns is not None,
        "kitti_devkit": _devkit_figures(kitti_segment_errors(gt_poses, est_poses)),
        "ape": {"align": align, "scale": absolute.alignment.scale, **_stats_dict(absolute.stats)},
        "rpe": [{"delta": d, "unit": u, "pairs": len(r.pairs), **_stats_dict(r.stats)} for d, u, r in relative],
    }


def _fmt(x: float | None, spec: str = ".6f") -> str:
    return "n/a" if x is None else format(x, spec)


def _stats_line(stats: dict) -> str:
    return "  ".join(f"{k} {_fmt(stats[k])}" for k in ("rmse", "mean", "median", "std", "min", "max"))


def format_evaluation(result: dict) -> str:
    """The text report of an evaluate() result."""
    kitti = result["kitti_devkit"]
    how = "matched by time" if result["matched_by_time"] else "one per frame"
    lines = [
        f"{result['est']} against {result['gt']}: {result['poses']} poses ({how})",
        f"KITTI devkit: t_rel {_fmt(kitti['t_rel_percent'], '.4f')} %"
        f"  r_rel {_fmt(kitti['r_rel_deg_per_100m'], '.4f')} deg/100m"
        f"  over {kitti['segments']} segments (segments start every 10 poses; speeds assume 10 Hz)",
        "  length m   t_rel %   r_rel deg/100m   segments",
    ]
    for row in kitti["by_length"]:
        t, r = _fmt(row["t_rel_percent"], ".4f"), _fmt(row["r_rel_deg_per_100m"], ".4f")
        lines.append(f"  {row['length_m']:8.0f}  {t:>8}  {r:>15}  {row['segments']:9d}")
    ape_ = result["ape"]
    lines.append(f"APE ({ape_['align']} alignment, scale {ape_['scale']:.6f}) m: {_stats_line(ape_)}")
    for r in result["rpe"]:
        unit = "frame" if r["unit"] == "frames" and r["delta"] == 1 else r["unit"]
        lines.append(f"RPE over {r['delta']:g} {unit} ({r['pairs']} pairs) m: {_stats_line(r)}")
    return "\n".join(lines)
