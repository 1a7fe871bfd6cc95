"""A smaller `make demo`: render, label, train the small network, evaluate on a held-out street; the
trained VIO-U must turn with the street (r_rel far below the 46 deg/100 m of no rotation at all) and beat
constant velocity in t_rel by a wide margin. `make demo` (3x the data, 2x the steps) checks every baseline;
at this size the student is not yet better than LSTM-IMU alone or strapdown (10.5 % against 6.3 and 8.8).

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


def invoke(cli, args: list[str]) -> str:
    result = CliRunner().invoke(cli, args)
    assert result.exit_code == 0, result.output
    return result.output


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("demo")
    for name, frames, seed in (("street_a", 200, 1), ("street_b", 100, 3), ("heldout", 140, 2)):
        invoke(labelgen, ["synth", "--out", str(root / "data" / name), *CAMERA, "--frames", str(frames),
                          "--seed", str(seed), "-j", "2"])  # fmt: skip
    labels = ["synthetic", "--root", str(root / "data"), "--out", str(root / "labels"), "-j", "2"]
    invoke(labelgen, [*labels, "--width", "320", "--height", "128"])
    train = ["train", "--config", "demo", "--labels", str(root / "labels")]
    invoke(trainer, [*train, "--out", str(root / "train"), "--steps", "400"])
    return root


def test_the_trained_model_turns_and_beats_constant_velocity(demo):
    args = ["eval", "--ckpt", f"VIO-U={demo / 'train' / 'best.pt'}", "--labels", str(demo / "labels")]
    output = invoke(trainer, [*args, "--seq", "heldout", "--out", str(demo / "eval"),
                              "--expect-better", "constant-velocity"])  # fmt: skip
    assert output.count(": passed") == 1
    table = json.loads((demo / "eval" / "metrics.json").read_text())["tables"]["VIO-U"]
    assert table["deepvio"]["mean"]["r_rel"] < 15  # measured 1.6; the landed model scored 62: it did not turn
    assert table["stereo-se3"]["mean"]["t_rel"] < table["deepvio"]["mean"]["t_rel"]  # the teacher is better still
