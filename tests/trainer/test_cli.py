"""trainer metrics: the report, its JSON form and one-line errors."""

from __future__ import annotations

import json
import logging
import re
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from trajectories import curve

from labelgen.core import se3
from labelgen.core.geometry import chain, inv_T
from labelgen.eval.evo import ape
from labelgen.eval.trajectory_io import write_kitti
from labelgen.readers.kitti import read_kitti_poses
from trainer.cli import main


def _kitti_pair(tmp_path: Path, frames: int = 300) -> tuple[Path, Path]:
    gt = curve(frames)
    est = chain(np.array([inv_T(a) @ b @ se3.exp(np.full(6, 1e-3)) for a, b in zip(gt[:-1], gt[1:], strict=True)]))
    write_kitti(tmp_path / "gt.txt", gt)
    write_kitti(tmp_path / "est.txt", est)
    return tmp_path / "gt.txt", tmp_path / "est.txt"


def test_trainer_metrics_prints_the_report(tmp_path):
    gt, est = _kitti_pair(tmp_path)
    result = CliRunner().invoke(main, ["metrics", "--gt", str(gt), "--est", str(est)])
    assert result.exit_code == 0, result.output
    assert "KITTI devkit: t_rel" in result.output and "APE (se3 alignment" in result.output
    assert "RPE over 1 frame (299 pairs)" in result.output and "RPE over 10 m" in result.output
    assert len([line for line in result.output.splitlines() if line.startswith("  ") and "00 " in line]) == 8


def test_trainer_metrics_json(tmp_path):
    gt, est = _kitti_pair(tmp_path)
    args = ["metrics", "--gt", str(gt), "--est", str(est), "--json", "--align", "sim3", "--rpe-delta", "5"]
    result = CliRunner().invoke(main, [*args, "--rpe-unit", "m"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    assert report["poses"] == 300 and report["ape"]["align"] == "sim3"
    assert [(r["delta"], r["unit"]) for r in report["rpe"]] == [(5.0, "m")]
    assert report["kitti_devkit"]["segments"] > 0 and len(report["kitti_devkit"]["by_length"]) == 8
    expected = ape(read_kitti_poses(gt), read_kitti_poses(est), "sim3").stats.rmse
    assert report["ape"]["rmse"] == pytest.approx(expected, rel=1e-12)


def test_trainer_metrics_gives_rotation_angles_and_writes_evos_result_files(tmp_path):
    gt, est = _kitti_pair(tmp_path)
    args = ["metrics", "--gt", str(gt), "--est", str(est), "--evo-results", str(tmp_path / "evo")]
    text = CliRunner().invoke(main, args)
    assert text.exit_code == 0, text.output
    assert "APE rotation angle deg: rmse" in text.output and "RPE over 1 frame rotation angle deg: rmse" in text.output
    report = json.loads(CliRunner().invoke(main, [*args, "--json"]).output)
    per_frame = np.degrees(np.linalg.norm(np.full(3, 1e-3)))  # the constant drift's rotation, every frame
    assert report["rpe"][0]["rotation_deg"]["rmse"] == pytest.approx(per_frame, rel=1e-9)
    assert report["ape"]["rotation_deg"]["count"] == 300
    found = sorted(p.relative_to(tmp_path / "evo").as_posix() for p in (tmp_path / "evo").rglob("*.zip"))
    assert found == [f"{m}/est.zip" for m in ("ape_angle_deg", "ape_trans_m")] + [
        f"{m}/est_{d}.zip" for m in ("rpe_angle_deg", "rpe_trans_m") for d in ("10m", "1frames")
    ]
    evo_files = pytest.importorskip("evo.tools.file_interface")
    loaded = evo_files.load_res_file(tmp_path / "evo" / "rpe_angle_deg" / "est_1frames.zip")
    assert loaded.stats["rmse"] == pytest.approx(per_frame, rel=1e-9) and loaded.info["est_name"] == str(est)


def test_trainer_metrics_errors_are_one_line(tmp_path):
    gt, est = _kitti_pair(tmp_path)
    missing = CliRunner().invoke(main, ["metrics", "--gt", str(gt), "--est", str(tmp_path / "none.txt")])
    assert missing.exit_code == 1 and "none.txt: trajectory file is missing" in missing.output
    est.write_text("\n".join(est.read_text().splitlines()[:-1]) + "\n")
    short = CliRunner().invoke(main, ["metrics", "--gt", str(gt), "--est", str(est)])
    assert short.exit_code == 1 and "300 poses" in short.output and "Traceback" not in short.output
    assert len(short.output.strip().splitlines()) == 1


def test_trainer_metrics_rpe_pairs_follow_evo_1_38_unless_asked_for_the_2018_ones(realdata):
    files = ["--gt", str(realdata / "evo" / "KITTI_00_gt.txt"), "--est", str(realdata / "evo" / "KITTI_00_ORB.txt")]
    args = ["metrics", *files, "--rpe-delta", "10", "--rpe-unit", "m", "--align", "none", "--json"]
    current = json.loads(CliRunner().invoke(main, args).output)["rpe"][0]
    old = json.loads(CliRunner().invoke(main, [*args, "--evo-2018-pairs"]).output)["rpe"][0]
    assert (current["pairs"], old["pairs"]) == (354, 353)
    assert current["rmse"] == pytest.approx(0.236763, rel=1e-5) and old["rmse"] == pytest.approx(0.226261, rel=1e-5)


def test_train_log_lines_give_the_total_steps_and_an_eta(trainer_labels, tmp_path, caplog):
    settings = ["log_every=1", "data.workers=0", "data.window=2", "data.val_fraction=0", "preset=small"]
    args = ["train", "--labels", str(trainer_labels), "--seq", "", "--out", str(tmp_path), "--steps", "3"]
    args += ["--batch-size", "2", "--set", "model.in_channels=2", *[x for s in settings for x in ("--set", s)]]
    with caplog.at_level(logging.INFO, logger="trainer.train_log"):
        result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    lines = [r.getMessage() for r in caplog.records if r.name == "trainer.train_log"]
    assert [line.split(":")[0] for line in lines] == ["step 1/3 train", "step 2/3 train", "step 3/3 train"]
    assert re.search(r", steps_per_s [0-9.]+, ETA \d\d:\d\d$", lines[0]), lines[0]
    assert lines[-1].endswith("ETA 00:00")
