"""APE and RPE as evo (``evo_ape`` / ``evo_rpe``) computes them, numpy only.

Umeyama SE(3) / Sim(3) alignment of the estimate's positions onto the ground
truth, the APE (translation part, and rotation angle of inv(gt_i) est_i), and
the RPE E = inv(inv(gt_i) gt_j) (inv(est_i) est_j) over pairs picked by frame
step or travelled path (translation part and rotation angle of E), with evo's
rigid inverses and its statistics. Poses are (N, 4, 4) T_world_cam; angles in
degrees (evo's ``-r angle_deg``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from labelgen.core.geometry import inv_T, linear, relative_pose
from labelgen.errors import MetricsError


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


def rotation_angles_deg(R: np.ndarray) -> np.ndarray:
    """Rotation angles |log(R)| (K,) in degrees of (K, 3, 3) rotations, in [0, 180] (evo's so3_log_angle).

    Like evo (through scipy's Rotation.from_matrix) each matrix is first replaced by the nearest
    rotation in the Frobenius norm, U V^T of its SVD: pose files keep a few digits, so their products
    are not quite orthogonal. Then theta = atan2(|v| / 2, (tr R - 1) / 2) with v = vee(R - R^T) =
    2 sin(theta) axis, exact near 0 and 180 degrees where arccos of the trace alone loses digits.
    """
    U, _, Vt = np.linalg.svd(R)
    R = U @ Vt  # (K, 3, 3); det +1 for the near-rotations it is given
    v = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=-1)  # (K, 3)
    cos = (np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0
    return np.degrees(np.arctan2(np.linalg.norm(v, axis=1) / 2.0, cos))


@dataclass(frozen=True)
class Ape:
    """Absolute pose error after alignment: errors (N,) position error in m, rotation_errors (N,) angle in deg,
    and the alignment applied to est."""

    errors: np.ndarray
    alignment: Similarity
    rotation_errors: np.ndarray

    @property
    def stats(self) -> ErrorStats:
        """Of the translation part (m)."""
        return ErrorStats.of(self.errors)

    @property
    def rotation_stats(self) -> ErrorStats:
        """Of the rotation angle (deg)."""
        return ErrorStats.of(self.rotation_errors)


def ape(gt: np.ndarray, est: np.ndarray, align: str = "se3") -> Ape:
    """evo_ape's translation part |p_gt - p_est'| and rotation angle |log(R_gt^T R_est')| (deg) per pose,
    est' = est aligned onto gt (see alignment)."""
    transform = alignment(gt, est, align)
    aligned = transform.apply_poses(est)
    angles = rotation_angles_deg(np.swapaxes(gt[:, :3, :3], 1, 2) @ aligned[:, :3, :3])
    return Ape(np.linalg.norm(aligned[:, :3, 3] - gt[:, :3, 3], axis=1), transform, angles)


RPE_UNITS = ("frames", "m")


def pairs_by_frames(n: int, delta: int) -> np.ndarray:
    """evo's consecutive pairs every delta frames (filter_pairs_by_index): (P, 2) (0, d), (d, 2d), ..."""
    ids = np.arange(0, n, delta)
    return np.column_stack([ids[:-1], ids[1:]]).astype(np.int64)


def pairs_by_path(poses: np.ndarray, delta: float, evo_2018: bool = False) -> np.ndarray:
    """evo's consecutive pairs by travelled path (filter_pairs_by_path, all_pairs=False), (P, 2).

    The path is summed from pose 0; each pose where it reaches delta (m) becomes a pair
    end and restarts the sum from zero. evo 1.38 counts pose 0 as the first pair start.
    evo_2018: the older rule of evo's 2018 releases (and of the result files they wrote),
    which starts at the first pair end, leaving the stretch from pose 0 out: one pair less.
    """
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)  # (N - 1,) m
    ids, travelled = ([] if evo_2018 else [0]), 0.0
    for i, step in enumerate(steps, start=1):
        travelled += step
        if travelled >= delta:
            ids.append(i)
            travelled = 0.0
    return np.array(list(zip(ids[:-1], ids[1:], strict=True)), dtype=np.int64).reshape(-1, 2)


@dataclass(frozen=True)
class Rpe:
    """Relative pose error: pairs (P, 2) of pose indices (i, j), translation errors (P,) in m and
    rotation_errors (P,) angle in deg."""

    pairs: np.ndarray
    errors: np.ndarray
    rotation_errors: np.ndarray

    @property
    def stats(self) -> ErrorStats:
        """Of the translation part (m)."""
        return ErrorStats.of(self.errors)

    @property
    def rotation_stats(self) -> ErrorStats:
        """Of the rotation angle (deg)."""
        return ErrorStats.of(self.rotation_errors)


def relative_errors(gt: np.ndarray, est: np.ndarray, pairs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """|t(E)| (P,) m and |log(R(E))| (P,) deg for E = inv(inv(gt_i) gt_j) (inv(est_i) est_j)
    (evo's RPE.rpe_base, rigid inverses)."""
    i, j = pairs[:, 0], pairs[:, 1]
    E = inv_T(relative_pose(gt[i], gt[j])) @ relative_pose(est[i], est[j])  # (P, 4, 4)
    return np.linalg.norm(E[:, :3, 3], axis=1), rotation_angles_deg(E[:, :3, :3])


def rpe(gt: np.ndarray, est: np.ndarray, delta: float, unit: str = "frames", evo_2018: bool = False) -> Rpe:
    """evo_rpe's translation part and rotation angle (deg) over consecutive pairs delta frames or delta m
    apart (path of est, as evo).

    gt, est: (N, 4, 4) T_world_cam of the same frames. evo_2018: the older pairs in metres, see pairs_by_path.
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
        pairs = pairs_by_path(est, delta, evo_2018)
    return Rpe(pairs, *relative_errors(gt, est, pairs))
