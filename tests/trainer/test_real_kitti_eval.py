"""Real KITTI with its real IMU: the 06 excerpt (51 frames) labelled with the IMU of
kitti-odom-imu-100hz-vsvio/06.mat, a tiny network trained on it for two steps, `trainer eval` on it:
the chain runs and every figure it reports is finite (a path of 60 m: APE/RPE, no devkit segments)."""

from __future__ import annotations

import json
import math
from pathlib import Path

from click.testing import CliRunner
from training import small_config

from labelgen.cli import main as labelgen_main
from trainer.cli import main as trainer_main
from trainer.config import from_dict
from trainer.train import train


def test_real_kitti_06_with_its_real_imu_labels_trains_and_evaluates(realdata: Path, tmp_path: Path):
    labels = tmp_path / "labels"
    args = ["kitti", "--root", str(realdata / "kitti-odom-06-excerpt"), "--seq", "06", "--out", str(labels)]
    args += ["--imu-mat-dir", str(realdata / "kitti-odom-imu-100hz-vsvio"), "--width", "320", "--height", "128"]
    labelled = CliRunner().invoke(labelgen_main, args)
    assert labelled.exit_code == 0, labelled.output
    assert "06 IMU: 100 Hz pre-resampled (.mat, 06.mat, its first 501 of 11001 rows" in labelled.output
    config = small_config(labels, tmp_path / "run", steps=2)
    config["model"] = {}  # the channels follow the shards
    last = train(from_dict(config)).last
    out = tmp_path / "eval"
    result = CliRunner().invoke(trainer_main, ["eval", "--ckpt", f"tiny={last}", "--labels", str(labels),
                                               "--seq", "06", "--out", str(out), "--device", "cpu"])  # fmt: skip
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "metrics.json").read_text())
    table = summary["tables"]["tiny"]
    for method in ("deepvio", "imu-branch", "lstm-imu", "stereo-se3", "constant-velocity"):
        figures = table[method]["sequences"]["06"]
        assert all(math.isfinite(figures[k]) for k in ("ape_se3_m", "ape_sim3_m", "rpe_m")), (method, figures)
    assert table["stereo-se3"]["sequences"]["06"]["rpe_m"] < 0.05  # the teacher holds on the real road
    assert math.isfinite(summary["latency"]["tiny"]["median_ms"])
    assert (out / "tiny" / "06_trajectory.png").is_file() and (out / "tiny" / "06" / "deepvio.tum").is_file()
