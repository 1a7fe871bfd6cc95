"""The quality gate: whether a registered pair can be trusted, and if not, why.

A flagged pair is kept, never dropped: its record says why in words (``reject_reason``, with the
figures) and the verdict names each failed check by a short stable code, by which rejections are
counted. Shards store only the words; :func:`reason_code` reads the code back from them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from labelgen.core.geometry import is_rigid, rotation_angle_deg
from labelgen.stages.registration_config import RegistrationConfig

if TYPE_CHECKING:
    from labelgen.stages.guess import Guess
    from labelgen.stages.registration import RegistrationResult

# reason code -> how the words of that check begin (the words add the figures)
CHECKS = {
    "not-rigid": "not a rigid transform",
    "few-inliers": "too few inliers",
    "low-fitness": "low fitness",
    "high-rmse": "rmse",
    "jump": "jump vs previous motion",
    "gyro": "rotation disagrees with gyro",
    "no-pnp": "no PnP solution",
    "far-scale": "scale rests on far points",
    "unexplained": "pose explains little of the image motion",
}
# the share of textured points that must look the same where the pose moves them (motion_verdict):
# right poses score 0.78-0.98 on real KITTI streets and highways, poses off by a whole step 0.10-0.26
MIN_MATCH_SHARE = 0.5
UNKNOWN = "other"  # the code of words no check writes (shards of other versions, hand-made records)


@dataclass(frozen=True)
class Verdict:
    """valid: whether the pair can be trusted; reason: why not, in words with figures ('; '-joined, None
    when valid); code: the failed checks' CHECKS codes ('+'-joined, None when valid)."""

    valid: bool
    reason: str | None
    code: str | None


def quality_gate(
    result: RegistrationResult,
    cfg: RegistrationConfig,
    previous_T: np.ndarray | None = None,
    gyro_T: np.ndarray | None = None,
    guess: Guess | None = None,
) -> Verdict:
    """The verdict on a registered pair (RegistrationResult) under cfg's limits.

    previous_T: the previous pair's T_prev_cur (4, 4), None to skip the jump
    check; gyro_T: the gyro's R_prev_cur, (3, 3) from gyro_rotation or the
    rotation block of a (4, 4) transform, None to skip the gyro check; guess: the
    initial guess (make_guess), None to skip the scale check of the 'pnp' guess.
    """
    T = result.T_prev_cur
    if not is_rigid(T, tol=1e-5):
        return _verdict([("not-rigid", "")])
    failed = []
    if result.inliers < cfg.min_inliers:
        failed.append(("few-inliers", f" {result.inliers} < {cfg.min_inliers}"))
    if result.fitness < cfg.min_fitness:
        failed.append(("low-fitness", f" {result.fitness:.2f} < {cfg.min_fitness:.2f}"))
    if result.inliers and result.inlier_rmse > cfg.max_inlier_rmse:
        failed.append(("high-rmse", f" {result.inlier_rmse:.3f} m > {cfg.max_inlier_rmse:.3f} m"))
    if previous_T is not None:
        jump = float(np.linalg.norm(T[:3, 3] - previous_T[:3, 3]))
        if jump > cfg.max_translation_jump:
            failed.append(("jump", f" {jump:.2f} m"))
    if gyro_T is not None:
        angle = rotation_angle_deg(np.asarray(gyro_T)[:3, :3].T @ T[:3, :3])
        if angle > cfg.max_rotation_vs_gyro:
            failed.append(("gyro", f" by {angle:.1f} deg"))
    if guess is not None and cfg.guess == "pnp":
        if guess.pnp is None:
            failed.append(("no-pnp", ": the step's length comes from the previous motion"))
        elif guess.pnp.near_inliers < cfg.min_scale_inliers:
            detail = f"{guess.pnp.near_inliers} of {guess.pnp.inliers} PnP inliers inside the depth band"
            failed.append(("far-scale", f": {detail} < {cfg.min_scale_inliers}"))
    return _verdict(failed)


def motion_verdict(share: float | None) -> Verdict:
    """The last check, for a pair the others let through: whether its pose explains the image motion.
    share: labelgen.stages.movers.rigid_match_share of the pair (None: it cannot tell, and the pair
    passes). A pose that ICP pulled towards no motion while the camera moved a whole step (a guess
    without the data it needs) passes the cloud checks, whose near points still overlap, but moves
    almost no textured point to where the next image shows it."""
    if share is None or share >= MIN_MATCH_SHARE:
        return Verdict(True, None, None)
    figures = f": {100 * share:.0f} % of the textured points match where it moves them < {100 * MIN_MATCH_SHARE:.0f} %"
    return _verdict([("unexplained", figures)])


def _verdict(failed: list[tuple[str, str]]) -> Verdict:
    """The verdict of the failed checks, (code, the figures after CHECKS[code]) each."""
    if not failed:
        return Verdict(True, None, None)
    reason = "; ".join(CHECKS[code] + figures for code, figures in failed)
    return Verdict(False, reason, "+".join(code for code, _ in failed))


def reason_code(reason: str | None) -> str:
    """The code of a rejection from its words (a record's reject_reason): the CHECKS codes of its
    '; '-joined parts, '+'-joined, UNKNOWN for a part no check writes and for None."""
    if not reason:
        return UNKNOWN
    return "+".join(_part_code(part) for part in reason.split("; "))


def _part_code(part: str) -> str:
    for code, words in CHECKS.items():
        if part == words or part.startswith((words + " ", words + ":")):
            return code
    return UNKNOWN
