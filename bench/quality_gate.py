"""Benchmark: the quality gate's cloud checks (fitness, point-to-plane RMS) against right and wrong poses.

Each pair of a sequence is labelled with the default settings; then its clouds are scored at its label
pose (the "right" pose: its error against ground truth is printed beside it) and at that pose made
wrong on purpose: moved by 5, 10 or 20 % of the step (at least 5 cm) in a random direction, or turned
by 0.2 or 0.5 deg about a random axis (seeded). Each gate judges every pose on the same clouds, and the
table gives the share of the poses it rejects: the default (the RMS over the best-fitting half of the
inliers, registration.rmse_share 0.5, at most 0.035 m; fitness >= 0.15) and the former gate (the RMS
over every inlier at most 0.08 m, fitness >= 0.3). A good gate rejects no right pose and as many wrong
ones as it can: the last line checks that the default rejects no more right poses than the former gate
on any sequence, and, on the sequences where the former gate rejects no right pose (elsewhere it
rejects poses whatever their error), catches no kind of wrong pose 2 points less often.

Sequences (60 frames each, rendered once into datasets/synthetic/gate_*): the KITTI-like street and
EuRoC-like room of bench/label_accuracy.py --quick, both with the harder movers (a truck filling a
quarter of the image), and a second hard street (seed 4) that the other benchmarks do not render, its
movers covering 30-50 % of the image; with DEEPVIO_REALDATA, real KITTI 06 (50 pairs) and real EuRoC
V1_01 (19 pairs).

    .venv/bin/python bench/quality_gate.py            # about 5 min on 2 cores, rendering included
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d

from labelgen.config import LabelConfig
from labelgen.core.geometry import relative_pose
from labelgen.pipeline import frame_geometry, register_pair
from labelgen.readers import open_sequence
from labelgen.readers.euroc import EurocReader
from labelgen.stages.depth import DEPTH_BANDS
from labelgen.stages.gate import quality_gate
from labelgen.stages.registration import RegistrationResult, best_share_rms, plane_residuals
from labelgen.stages.registration_config import RegistrationConfig
from labelgen.synth.config import SynthConfig
from labelgen.synth.sequence import render_once

ROOT = Path(__file__).resolve().parent.parent
SYNTH = ROOT / "datasets" / "synthetic"
FRAMES = 60
STEP_ERRORS = (0.05, 0.1, 0.2)  # of the step's length
TURNS_DEG = (0.2, 0.5)
MIN_STEP_M = 0.05  # a step shorter than this is moved by a share of 5 cm
POSES = ("right", *(f"{e:.0%} off" for e in STEP_ERRORS), *(f"{d} deg" for d in TURNS_DEG))


def former_gate(cfg: RegistrationConfig) -> RegistrationConfig:
    """The gate before the RMS over the best-fitting half and the lower fitness limit."""
    return replace(cfg, rmse_share=1.0, max_inlier_rmse=0.08, min_fitness=0.3)


def wrong_poses(T: np.ndarray, rng: np.random.Generator) -> list[np.ndarray]:
    """T moved by each STEP_ERRORS share of its step in a random direction, then T turned by each TURNS_DEG
    about a random axis (its translation kept)."""
    step = max(float(np.linalg.norm(T[:3, 3])), MIN_STEP_M)
    out = []
    for share in STEP_ERRORS:
        direction = rng.normal(size=3)
        moved = T.copy()
        moved[:3, 3] += share * step * direction / np.linalg.norm(direction)
        out.append(moved)
    for deg in TURNS_DEG:
        axis = rng.normal(size=3)
        turned = T.copy()  # the camera turned where it stands
        turned[:3, :3] = cv2.Rodrigues(axis / np.linalg.norm(axis) * np.radians(deg))[0] @ T[:3, :3]
        out.append(turned)
    return out


def judge(reader, cfg: LabelConfig, gates: dict[str, RegistrationConfig], seed: int, truth: bool) -> dict:
    """Per gate, per kind of pose (POSES): the share of the pairs rejected; and, with truth (the frames'
    T_world_cam is the camera's true pose), the label poses' errors. The pairs are registered as
    label_sequence registers them (register_pair, the accepted motion carried along), without the flow stage."""
    rng = np.random.default_rng(seed)
    (distance,) = {gate.max_correspondence_distance[-1] for gate in gates.values()}
    rejected = {name: np.zeros(len(POSES)) for name in gates}
    errors, previous_T = [], None
    prev = reader[0]
    geo_prev = frame_geometry(prev, cfg)
    for k in range(1, len(reader)):
        cur = reader[k]
        geo_cur = frame_geometry(cur, cfg)
        reg, valid_pair, _ = register_pair(prev, cur, geo_prev, geo_cur, previous_T, cfg)
        T = reg.T_prev_cur
        if truth and prev.T_world_cam is not None and cur.T_world_cam is not None:
            T_gt = relative_pose(prev.T_world_cam, cur.T_world_cam)
            errors.append(100 * np.linalg.norm(T[:3, 3] - T_gt[:3, 3]) / max(np.linalg.norm(T_gt[:3, 3]), 1e-9))
        for j, pose in enumerate([T, *wrong_poses(T, rng)]):
            # the gates share the correspondences and differ in how they judge them: found once per pose
            fitness, squares = plane_residuals(geo_cur.cloud, geo_prev.cloud, pose, distance)  # cur onto prev
            for name, gate in gates.items():
                rmse = best_share_rms(squares, gate.rmse_share)
                scored = RegistrationResult(pose, fitness, rmse, len(squares), None, 0.0, "none")
                rejected[name][j] += not quality_gate(scored, gate).valid
        previous_T = T if valid_pair else previous_T  # the accepted motion, as label_sequence carries it
        prev, geo_prev = cur, geo_cur
    pairs = len(reader) - 1
    shares = {name: 100 * counts / pairs for name, counts in rejected.items()}
    return dict(pairs=pairs, shares=shares, error_med=float(np.median(errors)) if errors else float("nan"))


def synthetic(name: str, cfg: SynthConfig, workers: int):
    """The reader of a sequence of this benchmark, rendered first unless an identical one exists."""
    render_once(cfg, SYNTH / name, workers)
    return open_sequence("synthetic", SYNTH, name)


def sequences(workers: int) -> list[tuple[str, object, LabelConfig, int]]:
    """(name, reader, labelling config, seed of the wrong poses) of each sequence."""
    street, room = LabelConfig(), LabelConfig(band=DEPTH_BANDS["euroc"])
    out = []
    kitti, euroc = (dict(layout=layout, frames=FRAMES) for layout in ("kitti", "euroc"))
    for name, folder, synth, labels in (
        ("KITTI-like street", "gate_kitti", dict(kitti, moving=4, seed=1), street),
        ("EuRoC-like room", "gate_euroc", dict(euroc, seed=2), room),
        ("hard street", "gate_kitti_hard", dict(kitti, moving=4, seed=1, movers="hard"), street),
        ("hard room", "gate_euroc_hard", dict(euroc, moving=2, seed=2, movers="hard"), room),
        ("hard street, seed 4", "gate_kitti_hard_4", dict(kitti, moving=4, seed=4, movers="hard"), street),
    ):
        cfg = SynthConfig.preset(synth.pop("layout"), **synth)
        out.append((name, synthetic(folder, cfg, workers), labels, len(out)))
    realdata = os.environ.get("DEEPVIO_REALDATA")
    if realdata:
        kitti = open_sequence("kitti", Path(realdata) / "kitti-odom-06-excerpt", "06")
        out.append(("real KITTI 06", kitti, street, len(out)))
        euroc_real = EurocReader(Path(realdata) / "euroc-V1_01-micro", ".")
        out.append(("real EuRoC V1_01", euroc_real, room, len(out)))
    else:
        print("real data left out: DEEPVIO_REALDATA is not set")
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--workers", type=int, default=2, help="processes for rendering")
    args = parser.parse_args()
    o3d.utility.set_max_threads(1)
    cv2.setNumThreads(1)
    started = time.perf_counter()
    todo = sequences(args.workers)
    header = " ".join(f"{p:>8}" for p in POSES)
    print(f"\nshare of the poses each gate rejects, % (label pose error: median % of the step)\n{'':38} {header}")
    rows = {"default": [], "former": []}
    for name, reader, cfg, seed in todo:
        gates = {"default": cfg.registration, "former": former_gate(cfg.registration)}
        result = judge(reader, cfg, gates, seed, truth=not isinstance(reader, EurocReader))
        error = "" if np.isnan(result["error_med"]) else f", label pose error {result['error_med']:.2f} %"
        print(f"{name} ({result['pairs']} pairs{error})")
        for gate, shares in result["shares"].items():
            rows[gate].append(shares)
            print(f"  {gate + ' gate':36} " + " ".join(f"{s:8.0f}" for s in shares))
    print("mean over the sequences")
    for gate, shares in rows.items():
        print(f"  {gate + ' gate':36} " + " ".join(f"{s:8.0f}" for s in np.mean(shares, axis=0)))
    d, f = np.array(rows["default"]), np.array(rows["former"])
    # where the former gate rejects right poses it rejects wrong ones too, whatever their error: wrong
    # poses are compared on the sequences where it rejects none of the right ones
    fair = f[:, 0] == 0
    fewer_right = bool((d[:, 0] <= f[:, 0]).all())
    as_many_wrong = bool((d[fair, 1:] >= f[fair, 1:] - 2).all())
    print(
        f"default against former gate: right poses rejected {d[:, 0].mean():.0f} against {f[:, 0].mean():.0f} % "
        f"(none more on any sequence: {'met' if fewer_right else 'MISSED'}); poses 10 % off caught "
        f"{d[fair, 2].mean():.0f} against {f[fair, 2].mean():.0f} % on the {fair.sum()} sequences where the former "
        f"gate rejects no right pose (no kind caught 2 points less on any: {'met' if as_many_wrong else 'MISSED'})"
    )
    print(f"\nbenchmark took {time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    main()
