"""How well the status S tracks the IMU bias: S against the synthetic world's true bias (numpy only).

S = [b_a (3) m/s^2, b_g (3) rad/s] in the IMU frame is the bias LSTM-IMU's
preintegration path subtracts from the readings (trainer.models.lstm_imu), so
after the status update (eqs. 8-10) it is an estimate of the sensor's bias.
The synthetic world writes the true biases per IMU sample to
``<sequence folder>/truth/imu_state.csv`` (labelgen.synth.writers: t_ns, p
(3), q xyzw (4), v (3), gyro bias (3), accel bias (3)).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from trainer.errors import DataError

CHECK_SECONDS = (10.0, 30.0)  # the times at which the tracking error is reported


@dataclass(frozen=True)
class BiasTruth:
    """t_ns (K,) int64 and the true gyro (K, 3) rad/s and accel (K, 3) m/s^2 biases, IMU frame."""

    t_ns: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray

    def at(self, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(gyro, accel) biases interpolated at t_ns (M,): two (M, 3) arrays."""
        t = np.asarray(t_ns, dtype=np.float64)
        cols = [np.interp(t, self.t_ns.astype(np.float64), c) for c in np.hstack([self.gyro, self.accel]).T]
        both = np.stack(cols, 1)  # [M x 6]
        return both[:, :3], both[:, 3:]


def read_bias_truth(folder: Path) -> BiasTruth | None:
    """The true biases of one synthetic sequence folder, or None when it has no truth/imu_state.csv;
    DataError naming the file when it is not the 17-column table labelgen writes."""
    path = Path(folder) / "truth" / "imu_state.csv"
    if not path.is_file():
        return None
    try:
        table = np.loadtxt(path, delimiter=",", ndmin=2)
    except ValueError as exc:
        raise DataError(f"{path}: expected comma-separated numbers ({exc})") from None
    if table.ndim != 2 or table.shape[1] != 17 or not len(table) or not np.isfinite(table).all():
        raise DataError(f"{path}: expected finite rows of 17 columns (t_ns, p, q, v, b_g, b_a), found {table.shape}")
    return BiasTruth(table[:, 0].astype(np.int64), table[:, 11:14], table[:, 14:17])


def find_bias_truth(roots, sequence: str) -> BiasTruth | None:
    """The truth of `sequence` from the first root that holds it: ROOT/<sequence>/truth (a synthetic
    data root) or ROOT/truth (ROOT is the sequence folder itself); None when no root does."""
    for root in roots:
        for folder in (Path(root) / sequence, Path(root)):
            truth = read_bias_truth(folder) if (folder / "meta.json").is_file() else None
            if truth is not None:
                return truth
    return None


def bias_tracking(t_ns: np.ndarray, status: np.ndarray, truth: BiasTruth) -> dict:
    """S against the true bias over one sequence.

    t_ns: (M,) the start time of each pair; status: (M, 6) the S each pair was fed. Returns the times
    (s from the start), S's gyro part and the true gyro bias per pair (lists, for plots and JSON), and
    per check time of CHECK_SECONDS (when the sequence lasts that long) the gyro error |S_g - b_g| and
    the relative error |S_g - b_g| / |b_g| (and the same for the accelerometer)."""
    t_s = (np.asarray(t_ns, dtype=np.float64) - t_ns[0]) * 1e-9
    b_g, b_a = truth.at(t_ns)
    S_a, S_g = status[:, :3], status[:, 3:]
    out = {"t_s": t_s.tolist(), "S_g": S_g.tolist(), "b_g": b_g.tolist(), "S_a": S_a.tolist(), "b_a": b_a.tolist()}
    checks = {}
    for seconds in CHECK_SECONDS:
        if t_s[-1] < seconds:
            continue
        k = int(np.searchsorted(t_s, seconds))
        g, a = np.linalg.norm(S_g[k] - b_g[k]), np.linalg.norm(S_a[k] - b_a[k])
        checks[f"{seconds:g}s"] = {
            "gyro_error": float(g),
            "gyro_relative": float(g / max(np.linalg.norm(b_g[k]), 1e-12)),
            "accel_error": float(a),
            "accel_relative": float(a / max(np.linalg.norm(b_a[k]), 1e-12)),
        }
    out["checks"] = checks
    return out


def plot_bias(path: Path, tracking: dict, title: str) -> Path:
    """Gyro (and accelerometer) bias per axis over time: S (solid) against the truth (dashed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    t = np.asarray(tracking["t_s"])
    for ax, (est, true, unit) in zip(axes, (("S_g", "b_g", "rad/s"), ("S_a", "b_a", "m/s^2")), strict=True):
        S, b = np.asarray(tracking[est]), np.asarray(tracking[true])
        for i, colour in enumerate(("tab:red", "tab:green", "tab:blue")):
            ax.plot(t, S[:, i], "-", color=colour, label=f"S {'xyz'[i]}")
            ax.plot(t, b[:, i], "--", color=colour, label=f"true {'xyz'[i]}")
        ax.set(xlabel="time (s)", ylabel=f"bias ({unit})", title=f"{'gyroscope' if est == 'S_g' else 'accelerometer'}")
    axes[0].legend(fontsize=7, ncol=3)
    fig.suptitle(title)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path
