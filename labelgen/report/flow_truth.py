"""How wrong are the flow labels the trainer uses? Scores against exact synthetic ground truth.

A **harmful mover** is a label pixel on a moving object whose rigid (ego-motion) flow, computed from the
exact depth and the exact camera motion, is off from the true flow by more than ``HARMFUL_PX`` at the
label resolution: a label there teaches wrong motion. **Contamination** is the share of the valid label
pixels (those the loss uses: valid, in pairs the quality gate accepted) that are harmful movers. Beside
it: the share of harmful movers left valid, the share of valid pixels off from the true flow by more than
``HARMFUL_PX`` (a KITTI Fl-style outlier rate), static EPE and coverage, and the paper's Table III
analogue (mean EPE of the valid labels on pairs with and without moving objects). Counts add over pairs
(:class:`FlowScore`), so shards and benchmarks sum them and report shares at the end.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import cv2
import numpy as np

from labelgen.core.geometry import inv_T, linear, transform_points
from labelgen.stages.depth import pixel_rays
from labelgen.stages.flow import resize_labels

HARMFUL_PX = 3.0  # px at the label resolution


def exact_rigid_flow(depth: np.ndarray, K: np.ndarray, T_prev_cur: np.ndarray) -> np.ndarray:
    """(H, W, 2) float64 flow of every pixel if the scene were static: exact depth (H, W) m (inf: sky,
    which moves as a direction), K (3, 3), T_prev_cur (4, 4) the true pose of camera t in camera t-1.
    NaN where the point lies behind the next camera."""
    h, w = depth.shape
    finite = np.isfinite(depth)
    X = pixel_rays(K, w, h) * np.where(finite, depth, 1.0)[..., None]  # (H, W, 3), sky: its direction
    T = inv_T(T_prev_cur)
    moved = np.where(finite[..., None], transform_points(T, X), linear(T[:3, :3], X))
    z = moved[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = linear(K, moved)[..., :2] / z[..., None]
    grid = np.stack(np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64)), axis=-1)
    return np.where((z > 1e-6)[..., None], uv - grid, np.nan)


@dataclass(frozen=True)
class LabelTruth:
    """The truth at the label resolution (h, w): flow (h, w, 2) float32 px (area mean of the true flow),
    static_flow (the same over the static pixels only, as the static EPE has always been measured),
    static (the label pixels a perfect mask keeps: at least half of their area static, under a quarter
    on movers), moving (any part on a mover) and harmful (moving, and the rigid flow is off by more
    than HARMFUL_PX)."""

    flow: np.ndarray
    static_flow: np.ndarray
    static: np.ndarray
    moving: np.ndarray
    harmful: np.ndarray


def label_truth(
    depth: np.ndarray, flow: np.ndarray, dynamic: np.ndarray, K: np.ndarray, T_prev_cur: np.ndarray, size: tuple
) -> LabelTruth:
    """Truth of one pair at the label size (w, h) from the previous frame's exact depth (H, W) m, flow
    (H, W, 2) px and dynamic mask (H, W) bool (labelgen.readers.synthetic.SyntheticTruth), K (3, 3) and
    the true T_prev_cur (4, 4)."""
    w, h = size
    rigid = exact_rigid_flow(depth, K, T_prev_cur)
    known = np.isfinite(flow).all(-1) & np.isfinite(rigid).all(-1)
    none = np.zeros_like(dynamic)
    static_flow, static, _ = resize_labels(np.nan_to_num(flow), known & np.isfinite(depth) & ~dynamic, dynamic, w, h)
    full, _, _ = resize_labels(np.nan_to_num(flow), known, none, w, h)
    error, has, _ = resize_labels(np.nan_to_num(flow - rigid), known, none, w, h)  # true minus rigid
    moving = cv2.resize(dynamic.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA) > 0
    harmful = moving & has & (np.linalg.norm(error, axis=-1) > HARMFUL_PX)
    return LabelTruth(full, static_flow, static, moving, harmful)


@dataclass
class FlowScore:
    """Pixel counts and EPE sums of the labels against the truth; they add over pairs."""

    pairs: int = 0
    valid: int = 0  # valid label pixels
    harmful: int = 0  # harmful mover pixels
    harmful_valid: int = 0  # harmful movers the mask left valid
    outliers: int = 0  # valid pixels whose label is off by > HARMFUL_PX
    static: int = 0  # static label pixels of the truth
    static_valid: int = 0  # of them, valid in the labels
    static_epe_sum: float = 0.0  # over static & valid
    moving_pairs: int = 0  # pairs that show a moving object
    moving_pairs_epe_sum: float = 0.0  # per-pair mean EPE over valid pixels, summed over such pairs
    still_pairs_epe_sum: float = 0.0  # the same over pairs without moving objects

    def add(self, other: FlowScore) -> FlowScore:
        return FlowScore(**{f.name: getattr(self, f.name) + getattr(other, f.name) for f in fields(self)})

    __add__ = add

    def figures(self) -> dict:
        """The shares and means (percent where a share); NaN where the denominator is empty."""
        still = self.pairs - self.moving_pairs
        return {
            "contamination_pct": _pct(self.harmful_valid, self.valid),
            "harmful_left_valid_pct": _pct(self.harmful_valid, self.harmful),
            "outliers_pct": _pct(self.outliers, self.valid),
            "static_coverage_pct": _pct(self.static_valid, self.static),
            "static_epe": self.static_epe_sum / self.static_valid if self.static_valid else float("nan"),
            "epe_moving_pairs": self.moving_pairs_epe_sum / self.moving_pairs if self.moving_pairs else float("nan"),
            "epe_still_pairs": self.still_pairs_epe_sum / still if still else float("nan"),
            "moving_pairs": self.moving_pairs,
            "pairs": self.pairs,
            "harmful_pixels": self.harmful,
        }

    def to_dict(self) -> dict:
        return asdict(self)


def _pct(num: float, den: float) -> float:
    return 100.0 * num / den if den else float("nan")


def score_labels(flow: np.ndarray, valid: np.ndarray, truth: LabelTruth) -> FlowScore:
    """Score one pair's labels, flow (h, w, 2) px and valid (h, w) bool, against its LabelTruth; pass
    valid all False for a pair the quality gate rejected (the loss leaves its pixels out)."""
    epe = np.linalg.norm(flow - truth.flow, axis=-1)
    sv = valid & truth.static
    static_epe = np.linalg.norm(flow - truth.static_flow, axis=-1)[sv]
    mean = float(epe[valid].mean()) if valid.any() else 0.0
    moving = bool(truth.moving.any())
    return FlowScore(
        pairs=1,
        valid=int(valid.sum()),
        harmful=int(truth.harmful.sum()),
        harmful_valid=int((valid & truth.harmful).sum()),
        outliers=int((valid & (epe > HARMFUL_PX)).sum()),
        static=int(truth.static.sum()),
        static_valid=int(sv.sum()),
        static_epe_sum=float(static_epe.sum()),
        moving_pairs=int(moving),
        moving_pairs_epe_sum=mean if moving else 0.0,
        still_pairs_epe_sum=0.0 if moving else mean,
    )


def format_figures(f: dict) -> str:
    """One line of the figures of FlowScore.figures()."""
    return (
        f"contamination {f['contamination_pct']:.2f} % of valid pixels; harmful movers left valid "
        f"{f['harmful_left_valid_pct']:.1f} % (of {f['harmful_pixels']}); valid pixels off by > {HARMFUL_PX:g} px "
        f"{f['outliers_pct']:.2f} %; static coverage {f['static_coverage_pct']:.1f} %, EPE {f['static_epe']:.3f} px; "
        f"label EPE on pairs with movers {f['epe_moving_pairs']:.3f} px ({f['moving_pairs']} pairs), "
        f"without {f['epe_still_pairs']:.3f} px ({f['pairs'] - f['moving_pairs']} pairs)"
    )
