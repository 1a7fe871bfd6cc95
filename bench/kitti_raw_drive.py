"""KITTI raw drive benchmark: a synthetic drive in the raw ``_sync`` layout labelled end to end.

Renders ``labelgen synth --layout kitti-raw`` (once, into datasets/synthetic/bench_kitti_raw), labels it
through ``label_dataset("kitti-raw", ...)`` twice, with the 100 Hz ``_extract`` oxts and with the 10 Hz
sync oxts only (the extract folder left out), and prints per run: per-pair label error against the oxts
ground truth (interpolated to the image stamps) and against the exact rendered poses, the scale ratio,
t_rel / r_rel; the same labels against the oxts poses taken at the oxts stamps (no interpolation); and
how far the IMU the LSTM would see (the shards' resampled samples) and the gyro rotation of each pair
are from the truth with either oxts rate.

    .venv/bin/python bench/kitti_raw_drive.py              # 120 frames at 1242x375 (~15 min on 2 busy cores)
    .venv/bin/python bench/kitti_raw_drive.py --frames 40  # a smoke run
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from labelgen.config import load_config
from labelgen.core.geometry import inv_T, rotation_angle_deg
from labelgen.readers import open_sequence
from labelgen.readers.kitti_drive import oxts_to_poses
from labelgen.readers.kitti_raw import read_oxts_table
from labelgen.report.table import format_table
from labelgen.report.trajectory import sequence_records
from labelgen.run import label_dataset
from labelgen.stages.guess import gyro_rotation
from labelgen.synth.config import SynthConfig
from labelgen.synth.sequence import already_rendered, render_sequence
from labelgen.synth.world import make_trajectory
from labelgen.synth.writers import KITTI_EPOCH_NS, SYNTH_DATE, SYNTH_DRIVE

ROOT = Path(__file__).resolve().parent.parent


def sync_only_root(drive: Path, folder: Path) -> Path:
    """A raw root that links everything of the drive's date folder except DRIVE_extract."""
    day = folder / SYNTH_DATE
    day.mkdir(parents=True)
    for item in (drive / SYNTH_DATE).iterdir():
        if not item.name.endswith("_extract"):
            (day / item.name).symlink_to(item)
    return folder


def pair_errors(labels: np.ndarray, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-pair translation (cm) and rotation (deg) errors of (N-1, 4, 4) labels against (N, 4, 4) poses."""
    E = inv_T(inv_T(poses[:-1]) @ poses[1:]) @ labels
    return 100 * np.linalg.norm(E[:, :3, 3], axis=1), np.array([rotation_angle_deg(R) for R in E[:, :3, :3]])


def describe(name: str, t: np.ndarray, r: np.ndarray) -> str:
    return (
        f"  {name}: per-pair error median {np.median(t):.2f} cm (p95 {np.percentile(t, 95):.2f}), "
        f"{np.median(r):.4f} deg (p95 {np.percentile(r, 95):.4f})"
    )


def imu_report(root: Path, records) -> str:
    """Gyro rotation per pair against the ground-truth rotation, through the reader's IMU intervals."""
    reader = open_sequence("kitti-raw", root, SYNTH_DRIVE)
    errors = []
    for r in records:
        frame = reader[r.index_cur]
        R_gyro = gyro_rotation(frame.imu, reader.T_cam_imu)
        if R_gyro is not None and r.gt_T_prev_cur is not None:
            errors.append(rotation_angle_deg(R_gyro.T @ r.gt_T_prev_cur[:3, :3]))
    return (
        f"  gyro rotation per pair vs ground truth: median {np.median(errors):.4f} deg, "
        f"max {np.max(errors):.4f} deg over {len(errors)} pairs"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=120)
    parser.add_argument("--workers", type=int, default=1)
    args = parser.parse_args()
    cfg = SynthConfig.preset("kitti-raw", frames=args.frames, seed=21)
    drive = ROOT / "datasets" / "synthetic" / "bench_kitti_raw"
    if not already_rendered(drive, cfg):
        print(f"rendering {cfg.frames} frames ({cfg.layout}, {cfg.width}x{cfg.height}) ...", flush=True)
        render_sequence(cfg, drive, workers=args.workers)
    config = load_config()
    with tempfile.TemporaryDirectory() as tmp:
        roots = {"100 Hz extract oxts": drive, "10 Hz sync oxts only": sync_only_root(drive, Path(tmp) / "sync")}
        runs = {}
        for name, root in roots.items():
            out = Path(tmp) / f"labels_{len(runs)}"
            summary = label_dataset("kitti-raw", root, out, config=config, workers=args.workers)
            runs[name] = (root, summary, sequence_records(out, SYNTH_DRIVE))
        reader = open_sequence("kitti-raw", drive, SYNTH_DRIVE)
        truth_cfg = SynthConfig(**json.loads((drive / "meta.json").read_text())["config"])
        T = make_trajectory(truth_cfg).pose((reader.times_ns - KITTI_EPOCH_NS) / 1e9)
        truth = inv_T(T[0]) @ T
        _, oxts, _ = read_oxts_table(reader.folder / "oxts")
        stale = oxts_to_poses(oxts) @ inv_T(reader.T_cam_imu)
        resampled = {}
        for name, (root, summary, records) in runs.items():
            print(f"\n== {name} ({len(records)} pairs)")
            print(format_table(summary.rows))
            print(f"  IMU: {summary.imu_status[SYNTH_DRIVE]}")
            labels = np.array([r.T_prev_cur for r in records])
            print(describe("against the interpolated oxts ground truth", *pair_errors(labels, reader.T_world_cam)))
            print(describe("against the exact rendered poses", *pair_errors(labels, truth)))
            print(describe("against the oxts poses at the oxts stamps (no interpolation)", *pair_errors(labels, stale)))
            print(imu_report(root, records))
            resampled[name] = np.array([np.hstack([r.imu_gyro, r.imu_accel]) for r in records])  # (P, 11, 6)
        fine, coarse = resampled.values()
        ok = np.isfinite(coarse).all(axis=(1, 2)) & np.isfinite(fine).all(axis=(1, 2))
        d = coarse[ok] - fine[ok]
        print(
            f"\nshard IMU (11 samples per pair), 10 Hz minus 100 Hz over {int(ok.sum())} pairs: "
            f"gyro RMS {np.degrees(np.sqrt(np.mean(d[..., :3] ** 2))):.3f} deg/s, "
            f"accel RMS {np.sqrt(np.mean(d[..., 3:] ** 2)):.3f} m/s^2; "
            f"{int((~ok).sum())} pairs without a full 10 Hz interval"
        )


if __name__ == "__main__":
    main()
