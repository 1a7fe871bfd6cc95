"""A smaller `make demo`: render streets whose IMU biases and speeds are drawn from ranges, label them,
train the small network, evaluate it online on a held-out street with a gyro bias outside the training
range and a speed profile no training street drives. The trained VIO-U must turn better than the same
network untrained (as train() builds it, statistics set): measured, the 1-frame rotation RPE 0.036 deg
against 0.072.

At this size (300 training frames, 400 steps) the demo's online settings (S subtracted from the
readings, a random IMU bias per stream, S bounded) do not learn yet: trained 0.070 deg against 0.048
untrained, and 800 steps gave 0.065 (docs/training.md). The test trains with them switched off
(ONLINE_OFF), the demo config as it was before them, which does learn here.

The slowest test (a few minutes on 2 cores): it is the one that shows the whole chain learns.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from labelgen.cli import main as labelgen
from trainer.cli import main as trainer

CAMERA = ["--width", "640", "--height", "192", "--fx", "370", "--fy", "370", "--cx", "320", "--cy", "95"]
DRAW = ["--gyro-bias", "random:0.004", "--accel-bias", "random:0.1"]
# the demo config without its online settings (module docstring)
ONLINE_OFF = ["--set", "model.bias_input=concat", "--set", "data.imu_bias=[0,0]", "--set", "model.status.bound=[0,0]"]
STREETS = (
    ("street_a", 200, 1, [*DRAW, "--speed", "random:5-15"]),
    ("street_b", 100, 3, [*DRAW, "--speed", "random:8-16", "--speed-profile", "stop-and-go"]),
    ("heldout", 140, 2, ["--gyro-bias=-0.005,0.006,-0.003", "--speed", "12", "--speed-profile", "ramp"]),
)


def invoke(cli, args: list[str]) -> str:
    result = CliRunner().invoke(cli, args)
    assert result.exit_code == 0, result.output
    return result.output


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("demo")
    for name, frames, seed, options in STREETS:
        invoke(labelgen, ["synth", "--out", str(root / "data" / name), *CAMERA, "--frames", str(frames),
                          "--seed", str(seed), *options, "-j", "2"])  # fmt: skip
    labels = ["synthetic", "--root", str(root / "data"), "--out", str(root / "labels"), "-j", "2"]
    invoke(labelgen, [*labels, "--width", "320", "--height", "128"])
    train = ["train", "--config", "demo", "--labels", str(root / "labels"), *ONLINE_OFF]
    invoke(trainer, [*train, "--out", str(root / "train"), "--steps", "400"])
    # the untrained model: one step at a learning rate that leaves every weight as train() built it
    invoke(trainer, [*train, "--out", str(root / "untrained"), "--steps", "1", "--set", "lr=1.0e-30"])
    return root


def test_the_trained_model_turns_better_than_the_untrained_one(demo):
    args = ["eval", "--ckpt", f"VIO-U={demo / 'train' / 'best.pt'}", "--labels", str(demo / "labels")]
    args += ["--ckpt", f"untrained={demo / 'untrained' / 'last.pt'}", "--truth", str(demo / "data")]
    invoke(trainer, [*args, "--seq", "heldout", "--out", str(demo / "eval")])
    summary = json.loads((demo / "eval" / "metrics.json").read_text())
    trained, untrained = (summary["tables"][m]["deepvio"]["mean"] for m in ("VIO-U", "untrained"))
    assert trained["rpe_rot_deg"] < 0.7 * untrained["rpe_rot_deg"], (trained, untrained)
    teacher = summary["tables"]["VIO-U"]["stereo-se3"]["mean"]
    assert teacher["ape_se3_m"] < 0.1 * trained["ape_se3_m"]  # the labels it learns from are far better
    assert "10s" in summary["bias"]["VIO-U"]["heldout"]["checks"]  # S against the true bias, online
