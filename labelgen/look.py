"""Look at labels: summaries of shards or output folders, pictures, trajectories, pose export, and the
table of a labelling run (from the manifest's per-shard figures).

Everything here reads shards through :func:`labelgen.shards.iter_records`.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from labelgen.core import se3
from labelgen.core.geometry import chain, inv_T, rotation_angle_deg
from labelgen.errors import LabelgenError, ShardFormatError
from labelgen.eval.kitti_devkit import kitti_segment_errors
from labelgen.eval.trajectory_io import write_kitti, write_tum
from labelgen.flow_truth import FlowScore, format_figures
from labelgen.shards import find_shards, flow_to_rgb, iter_records, read_info, shard_files, verify_shard
from labelgen.shards.manifest import file_digest, read_manifest
from labelgen.shards.preview import flow_key
from labelgen.stages.gate import reason_code


def summarise(path: Path) -> dict:
    """Per-sequence figures of a shard or folder: pairs, rejections, fitness, coverage, IMU, ground truth."""
    out: dict[str, dict] = {}
    for shard in find_shards([path]):
        info = read_info(shard)
        s = out.setdefault(
            info.sequence,
            {
                "dataset": info.dataset,
                "shards": 0,
                "pairs": 0,
                "rejected": {},
                "fitness": 0.0,
                "coverage": 0.0,
                "with_imu": 0,
                "with_gt": 0,
                "format": info.format,
                "training_size": info.calibration["training_size"],
            },
        )
        s["shards"] += 1
        for r in iter_records(shard):
            s["pairs"] += 1
            if not r.valid_pair:
                code = reason_code(r.reject_reason)
                s["rejected"][code] = s["rejected"].get(code, 0) + 1
            s["fitness"] += r.fitness
            s["coverage"] += float(r.valid.mean())
            s["with_imu"] += r.imu_t_ns is not None
            s["with_gt"] += r.gt_T_prev_cur is not None
    for s in out.values():
        s["fitness"] /= max(s["pairs"], 1)
        s["coverage"] /= max(s["pairs"], 1)
    return out


def format_summary(summary: dict) -> str:
    lines = []
    for seq, s in summary.items():
        rejected = sum(s["rejected"].values())
        lines.append(
            f"{s['dataset']} {seq}: {s['pairs']} pairs in {s['shards']} {s['format']} shard(s) at "
            f"{s['training_size'][0]}x{s['training_size'][1]}; {rejected} rejected; mean fitness {s['fitness']:.3f}; "
            f"flow coverage {100 * s['coverage']:.1f} %; IMU in {s['with_imu']}, ground truth in {s['with_gt']}"
        )
        for reason, n in sorted(s["rejected"].items()):
            lines.append(f"  rejected x{n}: {reason}")
    return "\n".join(lines)


def verify(path: Path) -> dict[str, list[str]]:
    """Problems of every shard (empty lists for good ones). In a folder with a manifest, each shard's record
    count, size and content digest are checked against it, and shards it does not list are problems."""
    path = Path(path)
    manifest = read_manifest(path) if path.is_dir() else None
    listed = {} if manifest is None else manifest["shards"]
    shards = shard_files(path)
    if not shards and not listed:
        raise LabelgenError("no shards (.mcap or .npz) in this folder", path)
    problems = {}
    for shard in shards:
        entry = listed.get(shard.name)
        problems[shard.name] = verify_shard(shard, expected_records=None if entry is None else entry.get("records"))
        if manifest is not None:
            problems[shard.name] += _manifest_problems(shard, entry)
    for name in sorted(set(listed) - {p.name for p in shards}):
        problems[name] = ["listed in manifest.json but missing"]
    return problems


def _manifest_problems(shard: Path, entry: dict | None) -> list[str]:
    """A shard against its manifest entry: listed, same size, same sha256."""
    if entry is None:
        return [f"{shard}: not listed in manifest.json (unfinished or foreign); the trainer ignores it"]
    if shard.stat().st_size != entry.get("bytes"):
        return [f"{shard}: {shard.stat().st_size} bytes, manifest.json lists {entry.get('bytes')}"]
    if "sha256" in entry and file_digest(shard) != entry["sha256"]:
        return [f"{shard}: content differs from manifest.json (sha256 mismatch): changed after it was written"]
    return []


def sequence_records(path: Path, sequence: str | None):
    """All records of one sequence, in order (the only sequence when None)."""
    shards = find_shards([path])
    sequences = sorted({read_info(p).sequence for p in shards})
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


VALID_COLOUR, DYNAMIC_COLOUR = (0, 200, 0), (230, 0, 0)  # mask overlays, RGB


def _overlay(image: np.ndarray, mask: np.ndarray, colour: tuple[int, int, int]) -> np.ndarray:
    rgb = cv2.cvtColor(image, cv2.COLOR_GRAY2RGB) if image.ndim == 2 else image.copy()
    rgb[mask] = (0.5 * rgb[mask] + 0.5 * np.array(colour)).astype(np.uint8)
    return rgb


def pair_picture(record, depth: np.ndarray | None) -> np.ndarray:
    """:func:`pair_figure` as one (h, w, 3) uint8 RGB picture."""
    import matplotlib.pyplot as plt

    fig = pair_figure(record, depth)
    fig.canvas.draw()
    picture = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return picture


def pair_figure(record, depth: np.ndarray | None):
    """The matplotlib figure of a pair, each panel titled and followed by its key:

    previous image | depth of the previous frame with a colour bar in metres (or a note when the dataset
    cannot be opened) / flow in the Middlebury colours with the colour-wheel key and its largest
    magnitude | the valid (green) and dynamic (red) masks on the image with their legend.
    depth: (H, W) m at any resolution (resized here), non-finite or <= 0 where unknown.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h, w = record.valid.shape
    fig = plt.figure(figsize=(2 * w / 100 * 1.25, 2 * h / 100 + 1.3), dpi=100, layout="constrained")
    grid = fig.add_gridspec(2, 4, width_ratios=[1, 0.16, 1, 0.34])
    axes = [[fig.add_subplot(grid[row, col]) for col in range(4)] for row in range(2)]
    for ax in (a for row in axes for a in row):
        ax.set_axis_off()
    (image_ax, _, depth_ax, bar_ax), (flow_ax, key_ax, mask_ax, legend_ax) = axes
    image_ax.imshow(record.image_prev, cmap="gray", vmin=0, vmax=255)
    image_ax.set_title(f"previous image (frame {record.index_prev})", fontsize=9)
    _depth_panel(fig, depth_ax, bar_ax, depth, record)
    _flow_panel(flow_ax, key_ax, record)
    _mask_panel(mask_ax, legend_ax, record)
    verdict = "valid" if record.valid_pair else f"REJECTED: {record.reject_reason}"
    fig.suptitle(f"{record.dataset} {record.sequence}, pair {record.index_prev} -> {record.index_cur}: {verdict}")
    return fig


def _depth_panel(fig, ax, bar_ax, depth: np.ndarray | None, record) -> None:
    import matplotlib

    h, w = record.valid.shape
    if depth is None:
        ax.imshow(np.zeros((h, w)), cmap="gray", vmin=0, vmax=1)
        ax.text(0.5, 0.5, "depth: dataset not available", color="white", ha="center", va="center",
                transform=ax.transAxes)  # fmt: skip
        ax.set_title("depth (recomputed from the dataset)", fontsize=9)
        return
    d = cv2.resize(
        np.nan_to_num(depth, nan=0.0, posinf=0.0).astype(np.float32), (w, h), interpolation=cv2.INTER_NEAREST
    )
    known = d > 0
    far = float(np.percentile(d[known], 95)) if known.any() else 1.0
    cmap = matplotlib.colormaps["turbo_r"].with_extremes(bad="black")
    image = ax.imshow(np.ma.masked_where(~known, d), cmap=cmap, vmin=0.0, vmax=max(far, 1e-3))
    ax.set_title(f"depth of frame {record.index_prev} (black: unknown)", fontsize=9)
    cax = bar_ax.inset_axes([0.0, 0.0, 0.16, 1.0])
    fig.colorbar(image, cax=cax, extend="max").set_label("depth (m)", fontsize=8)
    cax.tick_params(labelsize=7)


def _flow_panel(ax, key_ax, record) -> None:
    flow = record.flow.astype(np.float32)
    ok = record.valid & np.isfinite(flow).all(axis=-1)
    largest = float(np.linalg.norm(flow[ok], axis=-1).max()) if ok.any() else 0.0
    ax.imshow(flow_to_rgb(flow, record.valid))
    ax.set_title(f"flow {record.index_prev} -> {record.index_cur} (black: no label)", fontsize=9)
    key, inside = flow_key()
    key_ax.imshow(np.dstack([key, np.where(inside, 255, 0).astype(np.uint8)]))
    key_ax.set_title("direction\n(u right, v down)", fontsize=7)
    rim = f"rim = largest |flow|\n{largest:.1f} px" if largest > 0 else "no valid flow"
    key_ax.text(0.5, -0.08, rim, ha="center", va="top", fontsize=8, transform=key_ax.transAxes)


def _mask_panel(ax, legend_ax, record) -> None:
    from matplotlib.patches import Patch

    ax.imshow(_overlay(_overlay(record.image_prev, record.valid, VALID_COLOUR), record.dynamic, DYNAMIC_COLOUR))
    ax.set_title("masks", fontsize=9)
    handles = [
        Patch(color=np.array(VALID_COLOUR) / 255, label=f"valid flow\n{100 * record.valid.mean():.1f} %"),
        Patch(color=np.array(DYNAMIC_COLOUR) / 255, label=f"dynamic\n{100 * record.dynamic.mean():.1f} %"),
    ]
    legend_ax.legend(handles=handles, loc="center left", fontsize=8, frameon=False)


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


def recompute_depth(folder: Path, record) -> np.ndarray | None:
    """Depth of the pair's previous frame, recomputed from the dataset named in the folder's config.json.

    Shards do not store depth; None (with the reason logged) when the dataset cannot be opened.
    """
    import logging

    config = Path(folder) / "config.json"
    if not config.is_file():
        return None
    saved = json.loads(config.read_text())
    from labelgen.config import RunConfig
    from labelgen.core.configtree import build
    from labelgen.pipeline import frame_geometry
    from labelgen.readers import open_sequence

    options = {k: (None if v == "None" else Path(v)) for k, v in saved.get("reader_options", {}).items()}
    try:
        cfg = build(RunConfig, saved["config"])
        key = saved.get("sequence_keys", {}).get(record.sequence, record.sequence)
        reader = open_sequence(saved["dataset"], saved["root"], key, **options, colour=cfg.colour)
        return frame_geometry(reader[record.index_prev], cfg.labels).depth
    except LabelgenError as exc:
        logging.getLogger(__name__).warning("depth panel left empty: %s", exc)
        return None


# --- the table of a labelling run ------------------------------------------------------------------


def sequence_summary(sequence: str, stats: list) -> dict:
    """Figures of one sequence from its shards' ShardStats, in pair order."""
    pairs = sum(s.pairs for s in stats)
    rejected: dict[str, int] = {}
    for s in stats:
        for reason, n in s.rejected.items():
            rejected[reason] = rejected.get(reason, 0) + n
    out = {
        "sequence": sequence,
        "pairs": pairs,
        "rejected": sum(rejected.values()),
        "reasons": rejected,
        "fitness": sum(s.fitness_sum for s in stats) / max(pairs, 1),
        "coverage": sum(s.coverage_sum for s in stats) / max(pairs, 1),
    }
    epe_pairs = sum(s.epe_pairs for s in stats)
    if epe_pairs:
        out["flow_epe"] = sum(s.epe_sum for s in stats) / epe_pairs
    scores = [FlowScore(**s.truth) for s in stats if s.truth]
    if scores:
        out["against_truth"] = sum(scores, FlowScore()).figures()
    gt = [g for s in stats for g in s.gt_se3]
    if pairs and all(g is not None for g in gt):
        out.update(_pose_figures(np.array([x for s in stats for x in s.se3]), np.array(gt)))
    return out


MOVING_STEP_M = 0.05  # pairs whose true step is shorter do not enter the scale ratio


def _pose_figures(est_se3: np.ndarray, gt_se3: np.ndarray) -> dict:
    """Per-pair label errors against the ground truth (median and 95th percentile), the scale ratio
    |t_label| / |t_gt| (median, 5th and 95th percentiles over pairs that move), chained t_rel / r_rel."""
    est, gt = se3.exp(est_se3), se3.exp(gt_se3)
    t_err, r_err = [], []
    for E in inv_T(gt) @ est:
        t_err.append(np.linalg.norm(E[:3, 3]))
        r_err.append(rotation_angle_deg(E[:3, :3]))
    figures = {
        "t_err_med_cm": float(np.median(t_err) * 100),
        "t_err_p95_cm": float(np.percentile(t_err, 95) * 100),
        "r_err_med_deg": float(np.median(r_err)),
        "r_err_p95_deg": float(np.percentile(r_err, 95)),
    }
    step_est, step_gt = (np.linalg.norm(T[:, :3, 3], axis=1) for T in (est, gt))
    moving = step_gt > MOVING_STEP_M
    if moving.any():
        ratio = step_est[moving] / step_gt[moving]
        figures.update(scale_med=float(np.median(ratio)), scale_p05=float(np.percentile(ratio, 5)))
        figures["scale_p95"] = float(np.percentile(ratio, 95))
    segments = kitti_segment_errors(chain(gt), chain(est))
    if len(segments):
        figures.update(t_rel=segments.t_rel, r_rel=segments.r_rel, segments=len(segments))
    return figures


def format_timing(seconds: dict[str, float], pairs: int) -> str:
    """One line of where a labelling run's time went (RunSummary.seconds over its pairs labelled), e.g.
    'time per pair (median of 40 pairs, one core each): read 7 ms, disparity 15 ms, ...; a pair 170 ms'."""
    if not seconds:
        return "time per pair: no pairs labelled in this run"
    stages = ", ".join(f"{name} {1000 * s:.0f} ms" for name, s in seconds.items() if name != "pair")
    return f"time per pair (median of {pairs} pairs, one core each): {stages}; a pair {1000 * seconds['pair']:.0f} ms"


def format_table(rows: list[dict]) -> str:
    """A plain-text table, one line per sequence."""
    header = [
        "sequence",
        "pairs",
        "rejected",
        "fitness",
        "coverage",
        "t err cm",
        "r err deg",
        "scale",
        "t_rel %",
        "r_rel deg/100m",
        "flow EPE px",
    ]
    lines = [header]
    for r in rows:
        lines.append(
            [
                r["sequence"],
                str(r["pairs"]),
                str(r["rejected"]),
                f"{r['fitness']:.3f}",
                f"{100 * r['coverage']:.1f} %",
                _fmt(r, "t_err_med_cm", "{:.2f}"),
                _fmt(r, "r_err_med_deg", "{:.4f}"),
                _fmt(r, "scale_med", "{:.4f}"),
                _fmt(r, "t_rel", "{:.3f}"),
                _fmt(r, "r_rel", "{:.3f}"),
                _fmt(r, "flow_epe", "{:.3f}"),
            ]
        )
    widths = [max(len(line[i]) for line in lines) for i in range(len(header))]
    text = ["  ".join(cell.rjust(w) for cell, w in zip(line, widths, strict=True)) for line in lines]
    for r in rows:
        if r["reasons"]:
            text.append(f"{r['sequence']} rejected: " + ", ".join(f"{k} x{n}" for k, n in sorted(r["reasons"].items())))
        if "scale_med" in r:
            text.append(
                f"{r['sequence']}: label step / true step median {r['scale_med']:.4f} "
                f"(5-95 % {r['scale_p05']:.4f}-{r['scale_p95']:.4f}); per-pair error p95 "
                f"{r['t_err_p95_cm']:.2f} cm, {r['r_err_p95_deg']:.4f} deg"
            )
        if "against_truth" in r:
            text.append(f"{r['sequence']} labels against the true flow: {format_figures(r['against_truth'])}")
        if "segments" not in r and "t_err_med_cm" in r:
            text.append(f"{r['sequence']}: t_rel/r_rel need a path of more than 100 m")
    return "\n".join(text)


def _fmt(row: dict, key: str, spec: str) -> str:
    return spec.format(row[key]) if key in row else "-"
