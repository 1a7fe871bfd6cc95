"""Label accuracy benchmark: Stereo-se3, chained trajectory, 2D flow, dynamic mask, timings.

Synthetic (exact ground truth, rendered once into datasets/synthetic/):
  KITTI-like (>= 300 frames, ~1 m/frame, >= 3 moving cars), a highway (25 m/s, open road, guard
  rails, sparse far structure; the scale ratio and the PnP guess's tracking passes) and EuRoC-like
  (>= 300 frames at 20 Hz, strong rotations): per-pair Stereo-se3 error,
  the chained labels' KITTI devkit t_rel / r_rel, static-pixel 2D flow EPE
  at the training resolution with coverage, dynamic-mask precision and
  recall, registration backends x initial guesses side by side, and the
  per-stage time per pair on one core; the labels against the true flow (labelgen.report.flow_truth:
  contamination by harmful movers, outliers, Table III's EPE with and without movers), also on
  both layouts rendered with the harder movers (--movers hard).
Real (DEEPVIO_REALDATA): EuRoC V1_01 micro pairs against ground truth,
  Middlebury cones disparity, KITTI 00 frame 0 depth, and KITTI 06 frames 0-50 labelled
  through label_dataset (per-pair errors, p95, scale ratio against the official poses).

    .venv/bin/python bench/label_accuracy.py            # full run (~7 min on 2 cores once rendered)
    .venv/bin/python bench/label_accuracy.py --quick    # smaller sequences, for a smoke run
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from dataclasses import asdict, replace
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d

from labelgen.config import LabelConfig, RunConfig
from labelgen.core.geometry import chain, inv_T, relative_pose, rotation_angle_deg
from labelgen.eval.kitti_devkit import kitti_segment_errors
from labelgen.pipeline import label_sequence
from labelgen.readers import open_sequence
from labelgen.readers.euroc import EurocReader
from labelgen.readers.kitti import KittiReader
from labelgen.report.flow_truth import FlowScore, format_figures, label_truth, score_labels
from labelgen.run import label_dataset
from labelgen.stages.depth import DEPTH_BANDS, DepthBand, band_mask, disparity_to_depth
from labelgen.stages.disparity import DISPARITY, DisparityConfig, compute_disparity
from labelgen.stages.flow import camera_points, project_flow, resize_labels, rigid_flow_3d
from labelgen.stages.gate import reason_code
from labelgen.stages.guess import GUESSES
from labelgen.stages.registration import REGISTRATION
from labelgen.synth.config import SynthConfig
from labelgen.synth.sequence import render_once

ROOT = Path(__file__).resolve().parent.parent
SYNTH = ROOT / "datasets" / "synthetic"


def synthetic(name: str, cfg: SynthConfig, workers: int):
    """The reader of a benchmark sequence, rendered first unless an identical one exists."""
    render_once(cfg, SYNTH / name, workers)
    return open_sequence("synthetic", SYNTH, name)


def pose_error(T_est: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    """(translation error m, rotation error deg) of one relative pose."""
    E = inv_T(T_gt) @ T_est
    return float(np.linalg.norm(E[:3, 3])), rotation_angle_deg(E[:3, :3])


def ego_flow(depth: np.ndarray, K: np.ndarray, T_prev_cur: np.ndarray) -> np.ndarray:
    points = camera_points(depth, K)
    return project_flow(points, rigid_flow_3d(points, T_prev_cur), K)[0]


def evaluate(reader, cfg: LabelConfig, stop: int | None = None, truth: bool = True) -> dict:
    """Label pairs of a sequence and score them against ground truth."""
    keys = ("t_err", "r_err", "step", "scale", "valid", "epe", "coverage", "image_cov", "tp", "fp", "fn", "fn_all")
    rows = {k: [] for k in keys}
    gt_rel, est_rel, seconds, reasons = [], [], [], {}
    movers = FlowScore()
    for prev, cur, res in label_sequence(reader, cfg, stop=stop):
        T_gt = relative_pose(prev.T_world_cam, cur.T_world_cam)
        t, r = pose_error(res.T_prev_cur, T_gt)
        rows["t_err"].append(t), rows["r_err"].append(r), rows["valid"].append(res.valid_pair)
        step = float(np.linalg.norm(T_gt[:3, 3]))
        rows["step"].append(step), rows["scale"].append(np.linalg.norm(res.T_prev_cur[:3, 3]) / max(step, 1e-9))
        if not res.valid_pair:
            code = reason_code(res.reject_reason)  # reasons carry figures; count them by check
            reasons[code] = reasons.get(code, 0) + 1
        gt_rel.append(T_gt), est_rel.append(res.T_prev_cur), seconds.append(res.seconds)
        if truth:
            gt = reader.truth(prev.index)
            _score_flow(gt, res, prev.K, T_gt, cfg, rows)
            size = (cfg.flow.width, cfg.flow.height)
            truth_small = label_truth(gt.depth, gt.flow, gt.dynamic, prev.K, T_gt, size)
            movers = movers.add(score_labels(res.flow, res.valid & res.valid_pair, truth_small))
    out = {k: np.array(v) for k, v in rows.items()}
    out.update(gt=chain(np.array(gt_rel)), est=chain(np.array(est_rel)), seconds=seconds, reasons=reasons)
    out["movers"] = movers.figures()
    return out


def _score_flow(gt, res, K, T_gt, cfg: LabelConfig, rows: dict) -> None:
    """Static-pixel EPE at the training resolution, coverage, and dynamic-mask counts."""
    moving = np.isfinite(gt.depth) & (np.linalg.norm(gt.flow - ego_flow(gt.depth, K, T_gt), axis=-1) > 1.0)
    static = np.isfinite(gt.depth) & ~moving & np.isfinite(gt.flow).all(-1)
    g_flow, g_valid, _ = resize_labels(np.nan_to_num(gt.flow), static, moving, cfg.flow.width, cfg.flow.height)
    both = res.valid & g_valid
    rows["epe"].append(float(np.linalg.norm(res.flow - g_flow, axis=-1)[both].mean()) if both.any() else np.nan)
    rows["coverage"].append(both.sum() / max(g_valid.sum(), 1))
    rows["image_cov"].append(res.valid.mean())
    s = res.dense.stride
    moving = moving[::s, ::s]
    measured = np.isfinite(res.dense.depth_prev)
    dyn = res.dense.dynamic
    rows["tp"].append(int((dyn & moving).sum()))
    rows["fp"].append(int((dyn & ~moving & measured).sum()))
    rows["fn"].append(int((~dyn & moving & measured).sum()))
    rows["fn_all"].append(int((~dyn & moving).sum()))


def summary(name: str, ev: dict, kitti_metric: bool) -> dict:
    t, r = ev["t_err"] * 100, ev["r_err"]
    s = summary_quiet(ev) | {
        "t_med_cm": float(np.median(t)),
        "t_p95_cm": float(np.percentile(t, 95)),
        "r_med_deg": float(np.median(r)),
        "r_p95_deg": float(np.percentile(r, 95)),
        "step_m": float(np.median(ev["step"])),
    }
    if kitti_metric:
        seg = kitti_segment_errors(ev["gt"], ev["est"])
        s.update(t_rel=seg.t_rel, r_rel=seg.r_rel, segments=len(seg))
    if len(ev["epe"]):
        tp, fp, fn = ev["tp"].sum(), ev["fp"].sum(), ev["fn"].sum()
        s.update(
            epe_mean=float(np.nanmean(ev["epe"])),
            coverage=float(np.mean(ev["coverage"])),
            image_coverage=float(np.mean(ev["image_cov"])),
            dyn_precision=float(tp / max(tp + fp, 1)),
            dyn_recall=float(tp / max(tp + fn, 1)),
            dyn_recall_all=float(tp / max(tp + ev["fn_all"].sum(), 1)),
            dyn_pixels=int(tp + ev["fn_all"].sum()),
            movers=ev["movers"],
        )
    stages = {k: statistics.median(sec[k] for sec in ev["seconds"]) * 1000 for k in ev["seconds"][0]}
    s.update(stage_ms=stages, total_ms=sum(stages.values()))
    print_summary(name, s)
    return s


def print_summary(name: str, s: dict) -> None:
    print(f"\n== {name}: {s['pairs']} pairs, {s['rejected']} rejected {s['reasons'] or ''}")
    print(f"  Stereo-se3 translation error  median {s['t_med_cm']:.2f} cm   p95 {s['t_p95_cm']:.2f} cm")
    print(f"  Stereo-se3 rotation error     median {s['r_med_deg']:.4f} deg p95 {s['r_p95_deg']:.4f} deg")
    print(
        f"  per step of {s['step_m']:.2f} m: error median {s['t_med_pct']:.2f} % p95 {s['t_p95_pct']:.2f} %; "
        f"label step / true step median {s['scale_med']:.4f} (5-95 % {s['scale_p05']:.4f}-{s['scale_p95']:.4f})"
    )
    if "t_rel" in s:
        print(
            f"  chained labels, KITTI devkit  t_rel {s['t_rel']:.3f} %  r_rel {s['r_rel']:.3f} deg/100 m "
            f"({s['segments']} segments)"
        )
    if "epe_mean" in s:
        print(
            f"  static 2D flow EPE at 640x192 mean {s['epe_mean']:.3f} px; coverage {100 * s['coverage']:.1f} % "
            f"of static pixels ({100 * s['image_coverage']:.1f} % of the image)"
        )
        print(
            f"  dynamic mask precision {s['dyn_precision']:.3f} recall {s['dyn_recall']:.3f} on measured pixels "
            f"(recall {s['dyn_recall_all']:.3f} over all {s['dyn_pixels']} moving pixels)"
        )
        print(f"  labels against the true flow: {format_figures(s['movers'])}")
    stages = "  ".join(f"{k} {v:.0f}" for k, v in s["stage_ms"].items())
    print(f"  time per pair (ms, median): {stages}  total {s['total_ms']:.0f}")


def label_variants(base: LabelConfig) -> dict[str, LabelConfig]:
    """The scale fixes one at a time: the earlier single-pass PnP guess refined by ICP, the guided
    second tracking pass, and the default that keeps a PnP solution without ICP."""
    r = base.registration
    return {
        "single pass, ICP always": replace(base, registration=replace(r, guided_below=0, icp="always")),
        "guided pass, ICP always": replace(base, registration=replace(r, icp="always")),
        "guided pass, ICP fallback": base,
    }


def compare_scale_fixes(readers: dict, pairs: int) -> list[dict]:
    """Scale ratio, per-pair error (% of the step), registration time and rejections of each
    label_variants entry on each sequence, first `pairs` pairs."""
    print(f"\n== the scale of the labels: PnP tracking passes and ICP (first {pairs} pairs)")
    head = f"{'sequence':<12} {'variant':<26} {'scale med':>9} {'5-95 %':>15} {'t err %':>7} {'p95 %':>6} {'reg ms':>6}"
    print(head + " rejected")
    out = []
    for name, (reader, base) in readers.items():
        for label, cfg in label_variants(base).items():
            ev = evaluate(reader, cfg, stop=min(pairs + 1, len(reader)), truth=False)
            s = summary_quiet(ev) | {
                "registration_ms": statistics.median(x["registration"] for x in ev["seconds"]) * 1000
            }
            print(
                f"{name:<12} {label:<26} {s['scale_med']:>9.4f} {s['scale_p05']:>7.4f}-{s['scale_p95']:.4f} "
                f"{s['t_med_pct']:>7.2f} {s['t_p95_pct']:>6.2f} {s['registration_ms']:>6.0f} {s['rejected']} "
                f"{s['reasons'] or ''}"
            )
            out.append({"sequence": name, "variant": label} | s)
    return out


def summary_quiet(ev: dict) -> dict:
    """Counts, the scale ratio and the error per step (% of it) of an evaluate() result."""
    step = ev["step"]
    return {
        "pairs": len(step),
        "rejected": int((~ev["valid"]).sum()),
        "reasons": ev["reasons"],
        "scale_med": float(np.median(ev["scale"])),
        "scale_p05": float(np.percentile(ev["scale"], 5)),
        "scale_p95": float(np.percentile(ev["scale"], 95)),
        "t_med_pct": float(np.median(ev["t_err"] / step)) * 100,
        "t_p95_pct": float(np.percentile(ev["t_err"] / step, 95)) * 100,
    }


def compare_registration(reader, base: LabelConfig, pairs: int) -> list[dict]:
    """Every backend x guess strategy on the first `pairs` pairs."""
    print(f"\n== registration backends x initial guesses ({pairs} pairs of {reader.sequence})")
    print(
        f"  {'backend':<20} {'guess':<18} {'t med cm':>9} {'t p95 cm':>9} {'r med deg':>10} {'r p95 deg':>10} "
        f"{'ms/pair':>8} {'rejected':>8}"
    )
    table = []
    for backend in REGISTRATION:
        for guess in GUESSES:
            cfg = replace(base, registration=replace(base.registration, backend=backend, guess=guess))
            ev = evaluate(reader, cfg, stop=pairs + 1, truth=False)
            ms = statistics.median(s["registration"] for s in ev["seconds"]) * 1000
            row = dict(
                backend=backend,
                guess=guess,
                t_med_cm=float(np.median(ev["t_err"]) * 100),
                t_p95_cm=float(np.percentile(ev["t_err"], 95) * 100),
                r_med_deg=float(np.median(ev["r_err"])),
                r_p95_deg=float(np.percentile(ev["r_err"], 95)),
                ms=ms,
                rejected=int((~ev["valid"]).sum()),
            )
            table.append(row)
            print(
                f"  {backend:<20} {guess:<18} {row['t_med_cm']:9.2f} {row['t_p95_cm']:9.2f} {row['r_med_deg']:10.4f} "
                f"{row['r_p95_deg']:10.4f} {ms:8.0f} {row['rejected']:8d}",
                flush=True,
            )
    return table


def compare_disparity_scale(reader, base: LabelConfig, pairs: int) -> list[dict]:
    print(f"\n== SGBM at full and half resolution ({pairs} pairs)")
    table = []
    for scale in (1.0, 0.5):
        cfg = replace(base, disparity=replace(base.disparity, scale=scale))
        ev = evaluate(reader, cfg, stop=pairs + 1)
        row = dict(
            scale=scale,
            t_med_cm=float(np.median(ev["t_err"]) * 100),
            r_med_deg=float(np.median(ev["r_err"])),
            epe=float(np.nanmean(ev["epe"])),
            disparity_ms=statistics.median(s["disparity"] for s in ev["seconds"]) * 1000,
        )
        table.append(row)
        print(
            f"  scale {scale:.1f}: t med {row['t_med_cm']:.2f} cm, r med {row['r_med_deg']:.4f} deg, "
            f"flow EPE {row['epe']:.3f} px, disparity {row['disparity_ms']:.0f} ms"
        )
    return table


def real_euroc(realdata: Path, base: LabelConfig) -> dict:
    reader = EurocReader(realdata / "euroc-V1_01-micro", ".")
    ev = evaluate(reader, base, truth=False)
    t, r = ev["t_err"] * 100, ev["r_err"]
    gt_motion = [
        np.linalg.norm(relative_pose(a, b)[:3, 3]) * 100 for a, b in zip(ev["gt"][:-1], ev["gt"][1:], strict=True)
    ]
    out = dict(
        pairs=len(t),
        t_med_cm=float(np.median(t)),
        r_med_deg=float(np.median(r)),
        rejected=int((~ev["valid"]).sum()),
        gt_motion_med_cm=float(np.median(gt_motion)),
    )
    print(
        f"\n== real EuRoC V1_01 micro: {out['pairs']} pairs "
        f"(true motion median {out['gt_motion_med_cm']:.2f} cm/pair), "
        f"translation error median {out['t_med_cm']:.2f} cm, rotation {out['r_med_deg']:.4f} deg, "
        f"{out['rejected']} rejected"
    )
    return out


def real_middlebury(realdata: Path) -> list[dict]:
    folder = realdata / "middlebury2003-cones-pandora"
    left = cv2.imread(str(folder / "left.png"), cv2.IMREAD_GRAYSCALE)
    right = cv2.imread(str(folder / "right.png"), cv2.IMREAD_GRAYSCALE)
    gt = cv2.imread(str(folder / "disp_left.tif"), cv2.IMREAD_UNCHANGED)
    nonocc = cv2.imread(str(folder / "occlusion.png"), cv2.IMREAD_GRAYSCALE) > 0
    mask = (gt > 0) & nonocc
    print("\n== Middlebury 2003 cones (450x375, non-occluded pixels with ground truth)")
    out = []
    for name in DISPARITY:
        for scale in (1.0, 0.5) if name == "sgbm" else (1.0,):
            cfg = DisparityConfig(
                backend=name, scale=scale, num_disparities=64, checkpoint=os.environ.get("DEEPVIO_PSMNET_CHECKPOINT")
            )
            if name == "psmnet" and cfg.checkpoint is None:
                print("  psmnet: cannot run here (no weights; set DEEPVIO_PSMNET_CHECKPOINT to an official checkpoint)")
                continue
            d = compute_disparity(left, right, cfg)
            ok = mask & np.isfinite(d)
            err = np.abs(d - gt)
            row = dict(
                backend=name,
                scale=scale,
                epe=float(err[ok].mean()),
                bad3=float((err[ok] > 3).mean()),
                density=float(ok.sum() / mask.sum()),
            )
            out.append(row)
            print(
                f"  {name} scale {scale:.1f}: EPE {row['epe']:.2f} px, bad-3 {100 * row['bad3']:.1f} % "
                f"(on the {100 * row['density']:.1f} % of pixels it matched)"
            )
    return out


def real_kitti(realdata: Path) -> dict:
    frame = KittiReader(realdata / "kitti-odom-00-excerpt", "00")[0]
    d = compute_disparity(frame.left, frame.right, DisparityConfig())
    depth = disparity_to_depth(d, frame.K[0, 0], frame.baseline)
    finite = np.isfinite(depth)
    edges = [0, 2, 5, 10, 20, 30, 50, 80, np.inf]
    hist = np.histogram(depth[finite], bins=edges)[0] / depth.size
    band = band_mask(depth, DepthBand(*DEPTH_BANDS["kitti"]))
    print(
        f"\n== real KITTI 00 frame 0: valid depth {100 * finite.mean():.1f} % of pixels, in band "
        f"{DEPTH_BANDS['kitti']} m {100 * band.mean():.1f} %"
    )
    print(
        "  depth histogram (% of pixels): "
        + "  ".join(f"{lo:g}-{hi:g} m {100 * h:.1f}" for lo, hi, h in zip(edges[:-1], edges[1:], hist, strict=True))
    )
    return dict(valid=float(finite.mean()), in_band=float(band.mean()), histogram=hist.tolist())


def real_kitti_06(realdata: Path, base: LabelConfig) -> dict:
    """Labels of the 51 real frames of KITTI 06 through the library entry point, against the official poses."""
    with tempfile.TemporaryDirectory() as out:
        config = RunConfig(labels=base)
        run = label_dataset("kitti", realdata / "kitti-odom-06-excerpt", out, sequences=["06"], config=config)
    (row,) = run.rows
    print(
        f"\n== real KITTI 06 frames 0-50: {row['pairs']} pairs, {row['rejected']} rejected; per-pair error "
        f"median {row['t_err_med_cm']:.2f} cm (p95 {row['t_err_p95_cm']:.2f}), {row['r_err_med_deg']:.3f} deg "
        f"(p95 {row['r_err_p95_deg']:.3f}); label step / true step median {row['scale_med']:.4f} "
        f"(5-95 % {row['scale_p05']:.4f}-{row['scale_p95']:.4f})"
    )
    return {k: v for k, v in row.items() if k != "reasons"} | {"reasons": dict(row["reasons"])}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="60-frame sequences and fewer comparison pairs")
    parser.add_argument("--workers", type=int, default=2, help="processes for rendering")
    parser.add_argument("--json", type=Path, default=None, help="also write all figures to this file")
    args = parser.parse_args()
    frames = 60 if args.quick else 300
    pairs = 10 if args.quick else 30
    o3d.utility.set_max_threads(1)  # per-pair times are for one core
    cv2.setNumThreads(1)
    base = LabelConfig()
    results: dict = {"config": asdict(base)}
    started = time.perf_counter()
    kitti = synthetic("bench_kitti", SynthConfig.preset("kitti", frames=frames, moving=4, seed=1), args.workers)
    results["kitti_like"] = summary("synthetic KITTI-like", evaluate(kitti, base), kitti_metric=True)
    euroc_cfg = LabelConfig(band=DEPTH_BANDS["euroc"])
    euroc = synthetic("bench_euroc", SynthConfig.preset("euroc", frames=frames, seed=2), args.workers)
    results["euroc_like"] = summary("synthetic EuRoC-like", evaluate(euroc, euroc_cfg), kitti_metric=False)
    for layout, seed, cfg in (("kitti", 1, base), ("euroc", 2, euroc_cfg)):  # the harder movers (--movers hard)
        moving = 4 if layout == "kitti" else 2
        hard = SynthConfig.preset(layout, frames=frames, moving=moving, seed=seed, movers="hard")
        reader = synthetic(f"bench_{layout}_hard", hard, args.workers)
        name = f"synthetic {'KITTI' if layout == 'kitti' else 'EuRoC'}-like, hard movers"
        results[f"{layout}_like_hard"] = summary(name, evaluate(reader, cfg), kitti_metric=layout == "kitti")
    highway_cfg = SynthConfig.preset("kitti", scene="highway", frames=frames, moving=3, seed=5)
    highway = synthetic("bench_highway", highway_cfg, args.workers)
    results["highway"] = summary("synthetic highway (25 m/s)", evaluate(highway, base), kitti_metric=True)
    tracking = {"street": (kitti, base), "highway": (highway, base), "euroc-like": (euroc, euroc_cfg)}
    realdata = os.environ.get("DEEPVIO_REALDATA")
    if realdata:
        tracking["real KITTI 06"] = (open_sequence("kitti", Path(realdata) / "kitti-odom-06-excerpt", "06"), base)
    results["scale_fixes"] = compare_scale_fixes(tracking, 3 * pairs)
    results["registration"] = compare_registration(kitti, base, pairs)
    results["disparity_scale"] = compare_disparity_scale(kitti, base, pairs)
    if realdata:
        results["real_euroc"] = real_euroc(Path(realdata), euroc_cfg)
        results["middlebury"] = real_middlebury(Path(realdata))
        results["real_kitti"] = real_kitti(Path(realdata))
        results["real_kitti_06"] = real_kitti_06(Path(realdata), base)
    else:
        print("\nreal-data figures skipped: DEEPVIO_REALDATA is not set")
    print(f"\nbenchmark took {time.perf_counter() - started:.0f} s")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2, default=float) + "\n")


if __name__ == "__main__":
    main()
