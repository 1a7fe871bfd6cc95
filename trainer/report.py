"""Evaluation artifacts: pose files (KITTI and TUM), the metrics table in the layout of the paper's
Table I, top-view trajectory plots and error-versus-length plots.

Layout under the output folder:
  <model>/<sequence>/<method>.txt and <method>.tum   poses per method (gt included)
  <model>/<sequence>_trajectory.png, _errors.png      plots
  table.md, metrics.json                              every model, method and sequence
  evo/<metric>/<model>_<sequence>_<method>.zip       evo result files (evo_res reads them): APE after
                                                      SE(3) alignment and 1-frame RPE, translation (m)
                                                      and rotation angle (deg)
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from labelgen.eval import evo
from labelgen.eval.evo_results import write_ape_results, write_rpe_results
from labelgen.eval.kitti_devkit import errors_by_length, kitti_segment_errors
from labelgen.eval.trajectory_io import write_kitti, write_tum
from trainer.metrics import TRAJECTORY_ERRORS, SequenceResult

STYLE = {"gt": ("k", "-"), "deepvio": ("tab:red", "-"), "imu-branch": ("tab:blue", "--")}
STYLE |= {"stereo-se3": ("tab:green", ":"), "constant-velocity": ("tab:grey", "-."), "labels": ("k", "-")}


def write_poses(folder: Path, result: SequenceResult) -> list[Path]:
    """One KITTI and one TUM file per method of a sequence."""
    out = folder / result.sequence
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for method, poses in result.poses.items():
        write_kitti(out / f"{method}.txt", poses)
        write_tum(out / f"{method}.tum", result.t_ns, poses)
        written += [out / f"{method}.txt", out / f"{method}.tum"]
    return written


def write_evo_results(folder: Path, model: str, result: SequenceResult) -> list[Path]:
    """evo result zips of every method of a sequence against its gt (see the layout above); each names its
    estimate '<method> (<model>, <sequence>)', so evo_res tells them apart; none without ground truth."""
    if "gt" not in result.poses:
        return []
    gt, written = result.poses["gt"], []
    for method, poses in result.poses.items():
        if method == "gt":
            continue
        name, est_name = f"{model}_{result.sequence}_{method}", f"{method} ({model}, {result.sequence})"
        absolute, relative = evo.ape(gt, poses, "se3"), evo.rpe(gt, poses, 1)
        written += write_ape_results(folder, name, absolute, gt, poses, "se3", "gt", est_name, result.t_ns)
        written += write_rpe_results(folder, name, relative, gt, poses, 1, "frames", "gt", est_name, result.t_ns)
    return written


def plot_sequence(folder: Path, result: SequenceResult, title: str) -> tuple[Path, Path | None]:
    """Top view (x right, z forward of the first camera; the start marked) and t_rel / r_rel against segment
    length, titled with the sequence and the model (title); without ground truth ('gt') the top view
    alone (the errors plot is None)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plot_top_view(result.poses, f"sequence {result.sequence}, model {title}")
    top = folder / f"{result.sequence}_trajectory.png"
    fig.savefig(top, dpi=120, bbox_inches="tight")
    plt.close(fig)
    if "gt" not in result.poses:
        return top, None
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for method, poses in result.poses.items():
        if method == "gt":
            continue
        binned = errors_by_length(kitti_segment_errors(result.poses["gt"], poses))
        colour, line = STYLE.get(method, (None, "-"))
        axes[0].plot(binned.centre, binned.t_rel, line, marker="o", color=colour, label=method)
        axes[1].plot(binned.centre, binned.r_rel, line, marker="o", color=colour, label=method)
    axes[0].set(xlabel="segment length (m)", ylabel="t_rel (%)", title="translation error")
    axes[1].set(xlabel="segment length (m)", ylabel="r_rel (deg/100 m)", title="rotation error")
    axes[0].legend(fontsize=8)
    fig.suptitle(f"sequence {result.sequence}, model {title}: KITTI devkit error against segment length")
    errors = folder / f"{result.sequence}_errors.png"
    fig.savefig(errors, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return top, errors


def plot_top_view(poses: Mapping[str, np.ndarray], title: str):
    """A matplotlib figure: the (M + 1, 4, 4) poses by name from above (x right, z forward of the first
    camera), the start marked; 'gt' (or 'labels') drawn as the reference."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 6))
    for method, T in poses.items():
        colour, line = STYLE.get(method, (None, "-"))
        ax.plot(T[:, 0, 3], T[:, 2, 3], line, color=colour, label=method, lw=1.5 if method == "gt" else 1.2)
    start = next(iter(poses.values()))[0, :3, 3]  # every method starts at the first camera
    ax.plot(start[0], start[2], "o", color="tab:green", ms=8, label="start", zorder=5)
    ax.set(xlabel="x (m)", ylabel="z (m)", title=title, aspect="equal")
    ax.legend(fontsize=8)
    return fig


def _cell(x: float | None, digits: int = 2) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{x:.{digits}f}"


def format_table(tables: Mapping[str, dict]) -> str:
    """Markdown in the layout of the paper's Table I: one row per model and method, t_rel (%) and
    r_rel (deg/100 m) per sequence, then the mean over sequences."""
    tables = {model: table for model, table in tables.items() if table}  # {}: no sequence with ground truth
    if not tables:
        return "no sequence with ground truth: trajectories and plots only, no metrics"
    first = next(iter(tables.values()))
    sequences = list(next(iter(first.values()))["sequences"])
    head = ["model", "method"] + [f"{s} t_rel" for s in sequences] + [f"{s} r_rel" for s in sequences]
    head += ["avg t_rel", "avg r_rel", "avg APE m", "avg APE sim3 m", "avg RPE m", "avg APE deg", "avg RPE deg"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for model, table in tables.items():
        for method, row in table.items():
            per = row["sequences"]
            cells = [model, method] + [_cell(per[s]["t_rel"]) for s in sequences]
            cells += [_cell(per[s]["r_rel"]) for s in sequences] + [_cell(row["mean"]["t_rel"])]
            cells += [_cell(row["mean"]["r_rel"])]
            cells += [_cell(row["mean"].get(k), 3) for k in TRAJECTORY_ERRORS]
            lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    lines.append(
        "t_rel: % of distance, r_rel: deg/100 m, KITTI devkit segments of 100..800 m ('-': a path under 100 m); "
        "APE: RMSE after SE(3) / Sim(3) alignment, RPE: 1-frame translation RMSE, APE / RPE deg: RMSE of their "
        "rotation angles (SE(3) alignment, 1 frame; all as evo); avg: mean over sequences."
    )
    return "\n".join(lines)


def latency_summary(latencies: Sequence[float]) -> dict:
    """Median and 90th percentile of per-call model time (ms), the first 5 calls (warm-up) left out."""
    steady = np.asarray(latencies[5:] if len(latencies) > 10 else latencies)
    return {"median_ms": float(np.median(steady)), "p90_ms": float(np.percentile(steady, 90)), "calls": len(steady)}


def write_json(path: Path, data) -> None:
    """JSON with nan written as null."""
    path.write_text(json.dumps(_clean(data), indent=2, sort_keys=True) + "\n")


def _clean(x):
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_clean(v) for v in x]
    if isinstance(x, float | np.floating):
        return float(x) if math.isfinite(x) else None
    return x


def comparisons(
    tables: Mapping[str, dict], baselines: Sequence[str], models: Sequence[str] | None = None
) -> list[tuple[str, str, float, float, bool]]:
    """(model, baseline, model t_rel, baseline t_rel, model better) for each model and baseline,
    on the mean-over-sequences t_rel; a nan figure is never better. A baseline is a method of the
    model's own table (lstm-imu, gyro-const-speed, ...) or the name of another evaluated checkpoint,
    whose output row stands for it (e.g. an IMU-only network trained on its own). models: the
    checkpoints to check (default: every one that is not named as a baseline)."""
    rows = []
    models = [m for m in tables if m not in baselines] if models is None else list(models)
    for model in models:
        table = tables[model]
        if not table:
            raise ValueError(f"{model} has no metrics: no sequence evaluated has ground truth")
        ours = table["deepvio"]["mean"]["t_rel"]
        for baseline in baselines:
            if baseline in table:
                theirs = table[baseline]["mean"]["t_rel"]
            elif baseline in tables:
                theirs = tables[baseline]["deepvio"]["mean"]["t_rel"]
            else:
                known = ", ".join([*table, *tables])
                raise ValueError(f"no baseline {baseline!r}; the tables have {known}")
            better = bool(np.isfinite(ours) and (not np.isfinite(theirs) or ours < theirs))
            rows.append((model, baseline, ours, theirs, better))
    return rows


def format_robustness(tables: Mapping[str, dict]) -> str:
    """Markdown: one row per model, method and test (the paper's Table IV), with how far the test moved
    the integrated gyro, deg: RMS per pair and over runs of 100 pairs ('-' where it does not apply)."""
    lines = [
        "| model | test | method | t_rel | r_rel | APE m | gyro change deg/pair | over 100 pairs |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for model, table in tables.items():
        for test, entry in table.items():
            change = entry["gyro_change"]
            moved = "- | -" if change is None else f"{change['pair_rms_deg']:.4f} | {change['run_deg']:.3f}"
            for method, v in entry["methods"].items():
                figures = f"{_cell(v['t_rel'])} | {_cell(v['r_rel'])} | {_cell(v.get('ape_se3_m'), 3)}"
                lines.append(f"| {model} | {test} | {method} | {figures} | {moved} |")
    return "\n".join(
        lines + ["", "gyro change: what the test did to the rotation the IMU reports (100 pairs: the median |sum|)."]
    )
