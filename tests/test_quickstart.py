"""The README's KITTI quick start, typed as written (apart from size options) in a checkout whose
datasets/kitti and datasets/kitti_raw hold a synthetic KITTI tree: sequences 00-10 rendered by
`labelgen synth --layout kitti` (a few frames each, raw oxts IMU), labelled, trained, evaluated on 09
and 10 down to the devkit table; a second `make eval` labels nothing new."""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

ROOT = Path(__file__).resolve().parent.parent
FRAMES = 6  # 5 pairs: one window of the paper preset's 4 per sequence
# Size options only: small renders and labels, the small network for two steps, every option on the CPU.
SIZES = {
    "labelgen kitti": ["--width", "320", "--height", "128", "-j", "2"],
    "make train": ["DEVICE=cpu", "TRAIN_ARGS=--steps 2 --batch-size 2 -j 0 --set preset=small"],
    "make eval": ["DEVICE=cpu", "LABEL_ARGS=--width 320 --height 128 -j 2"],
}
PAIRS = ("--pairs 0,100", "--pairs 0,4")  # the pictures of `labelgen inspect`: pairs the short sequence has


def quick_start_commands() -> list[str]:
    """The commands of the README's 'Quick start on KITTI' block after the set-up line."""
    text = (ROOT / "README.md").read_text()
    section = text.split("## Quick start on KITTI", 1)[1]
    block = re.search(r"```sh\n(.*?)```", section, re.S).group(1)
    lines = [line.split("#", 1)[0].strip() for line in block.splitlines()]
    return [line for line in lines if line and not line.startswith("make setup")]


def synthetic_kitti_tree(root: Path) -> None:
    """root/datasets/kitti (sequences/00-10, poses/) and root/datasets/kitti_raw (one synthetic raw drive
    per sequence, odometry_mapping.txt), from `labelgen synth --layout kitti` renders."""
    from labelgen.cli import main

    kitti, raw = root / "datasets" / "kitti", root / "datasets" / "kitti_raw"
    mapping = []
    for k in range(11):
        seq, drive = f"{k:02d}", f"2000_01_01_drive_{k:04d}"
        render = root / "renders" / seq
        args = ["synth", "--layout", "kitti", "--out", str(render), "--frames", str(FRAMES), "--seed", str(k)]
        result = CliRunner().invoke(main, [*args, "--width", "496", "--height", "150", "-j", "1"])
        assert result.exit_code == 0, result.output
        shutil.copytree(render / "sequences" / "00", kitti / "sequences" / seq)
        (kitti / "poses").mkdir(parents=True, exist_ok=True)
        shutil.copy(render / "poses" / "00.txt", kitti / "poses" / f"{seq}.txt")
        day = render / "raw" / "2000_01_01"
        for part in ("sync", "extract"):
            shutil.copytree(day / f"2000_01_01_drive_0001_{part}", raw / "2000_01_01" / f"{drive}_{part}")
        for calib in day.glob("calib_*.txt"):
            shutil.copy(calib, raw / "2000_01_01" / calib.name)
        mapping.append(f"{seq} {drive} 0 {FRAMES - 1}\n")
    (raw / "odometry_mapping.txt").write_text("".join(mapping))


def run(line: str, cwd: Path, venv: Path) -> str:
    """One README line with its size options, as a user in the activated environment types it."""
    words = shlex.split(line.replace(*PAIRS))
    extra = next((v for k, v in SIZES.items() if line.startswith(k)), [])
    if words[0] == "make":  # the checkout's Makefile, its environment already set up
        words = ["make", "-s", "-f", str(ROOT / "Makefile"), f"VENV={venv}", "-o", f"{venv}/.installed", *words[1:]]
    env = {k: v for k, v in os.environ.items() if not k.startswith("MAKE")}
    env |= {"PATH": f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}", "PYTHONPATH": str(ROOT)}
    result = subprocess.run([*words, *extra], cwd=cwd, env=env, capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, f"{line}\n{result.stdout}\n{result.stderr}"
    return result.stdout + result.stderr


@pytest.mark.skipif(shutil.which("make") is None, reason="make is not installed")
def test_the_readme_kitti_quick_start_runs_from_datasets_to_the_evaluation_table(tmp_path):
    venv = Path(sys.prefix)
    if not (venv / "bin" / "labelgen").is_file():
        pytest.skip("the console scripts are not installed in this environment")
    commands = quick_start_commands()
    assert commands[:3] == ["labelgen kitti --seq 00-08", "make train", "make eval"], commands
    synthetic_kitti_tree(tmp_path)
    outputs = [run(line, tmp_path, venv) for line in commands]
    assert (tmp_path / "runs" / "label_trajectory.png").is_file()
    assert "IMU: 100 Hz raw oxts" in outputs[0] and "0 gaps" in outputs[0]
    assert "model.in_channels 2, as the shards' pairs (grey)" in outputs[1] and "trained 2 steps" in outputs[1]
    table = outputs[2]
    assert "| VIO-U | deepvio |" in table and "09 t_rel" in table and "10 t_rel" in table
    assert "avg APE m" in table and "avg RPE m" in table
    for name in ("09_trajectory.png", "09_errors.png", "10_trajectory.png", "10_errors.png"):
        assert (tmp_path / "runs" / "eval" / "VIO-U" / name).stat().st_size > 1000
    shards = {p: p.stat().st_mtime_ns for p in (tmp_path / "labels" / "kitti").glob("*.mcap")}
    again = run("make eval", tmp_path, venv)
    assert "| VIO-U | deepvio |" in again  # labelled nothing new (the skip is logged at -v): the shards untouched
    assert {p: p.stat().st_mtime_ns for p in (tmp_path / "labels" / "kitti").glob("*.mcap")} == shards
