"""The chained label trajectory of a sequence: its records in order, the poses, a KITTI or TUM pose
file (``labelgen export-poses``) and a top-view plot against ground truth (``labelgen inspect --plot``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from labelgen.core.geometry import chain
from labelgen.errors import LabelgenError, ShardFormatError
from labelgen.eval.trajectory_io import write_kitti, write_tum
from labelgen.shards import find_shards, iter_records, read_info


def label_sequences(path: Path) -> list[str]:
    """The sequences of a label folder, sorted."""
    return _sequences(find_shards([path]))


def _sequences(shards) -> list[str]:
    return sorted({read_info(p).sequence for p in shards})


def sequence_records(path: Path, sequence: str | None):
    """All records of one sequence, in order (the only sequence when None)."""
    shards = find_shards([path])
    sequences = _sequences(shards)
    if sequence is None:
        if len(sequences) != 1:
            raise LabelgenError(f"several sequences ({', '.join(sequences)}): choose one with --seq", path)
        sequence = sequences[0]
    if sequence not in sequences:
        raise LabelgenError(f"no sequence '{sequence}' here; found: {', '.join(sequences)}", path)
    return [r for p in shards if read_info(p).sequence == sequence for r in iter_records(p)]


def label_trajectory(records) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Frame times (N+1,) ns, chained label poses (N+1, 4, 4) from the first frame, ground truth or None."""
    for a, b in zip(records[:-1], records[1:], strict=False):
        if b.index_prev != a.index_cur:
            raise ShardFormatError(f"pairs are not contiguous: {a.index_cur} is followed by {b.index_prev}")
    times = np.array([records[0].t_prev_ns] + [r.t_cur_ns for r in records], dtype=np.int64)
    est = chain(np.array([r.T_prev_cur for r in records]))
    gt = None
    if all(r.gt_T_prev_cur is not None for r in records):
        gt = chain(np.array([r.gt_T_prev_cur for r in records]))
    return times, est, gt


def export_poses(path: Path, sequence: str | None, out: Path, tum: bool) -> int:
    """Write the chained label trajectory as KITTI (12 numbers per line) or TUM; returns the pose count."""
    records = sequence_records(path, sequence)
    times, poses, _ = label_trajectory(records)
    out.parent.mkdir(parents=True, exist_ok=True)
    if tum:
        write_tum(out, times, poses)
    else:
        write_kitti(out, poses)
    return len(poses)


def plot_trajectory(path: Path, sequence: str | None, out: Path) -> None:
    """Top view (x-z of the first camera) of the chained labels against ground truth, the start marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = sequence_records(path, sequence)
    _, est, gt = label_trajectory(records)
    fig, ax = plt.subplots(figsize=(7, 6))
    if gt is not None:
        ax.plot(gt[:, 0, 3], gt[:, 2, 3], "k-", label="ground truth")
    ax.plot(est[:, 0, 3], est[:, 2, 3], "r-", label="chained Stereo-se3 labels")
    ax.plot(est[0, 0, 3], est[0, 2, 3], "o", color="tab:green", ms=8, label=f"start (frame {records[0].index_prev})")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(f"{records[0].dataset} {records[0].sequence}: {len(records)} pairs")
    ax.legend()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110, bbox_inches="tight")
    plt.close(fig)
