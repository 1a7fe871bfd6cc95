"""The labelgen command line: help texts, one-line errors, info on real data, a synth smoke run."""

from __future__ import annotations

from pathlib import Path

import pytest
from click.testing import CliRunner

from labelgen.cli import main


@pytest.fixture
def runner() -> CliRunner:
    return CliRunner()


def test_help(runner: CliRunner):
    result = runner.invoke(main, ["--help"])
    assert result.exit_code == 0, result.output
    assert "synth" in result.output and "info" in result.output


def test_synth_help_documents_options(runner: CliRunner):
    result = runner.invoke(main, ["synth", "--help"])
    assert result.exit_code == 0, result.output
    for option in ("--frames", "--trajectory", "--moving", "--seed", "--imu-noise"):
        assert option in result.output
    assert "Number of stereo frames" in result.output


def test_info_missing_root_is_one_error_line(runner: CliRunner, tmp_path: Path):
    root = tmp_path / "nowhere"
    result = runner.invoke(main, ["info", "kitti", "--root", str(root)])
    assert result.exit_code == 1
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ")
    assert str(root) in lines[0] and "sequences" in lines[0]
    assert "Traceback" not in result.output


def test_info_real_kitti(runner: CliRunner, realdata: Path):
    result = runner.invoke(main, ["info", "kitti", "--root", str(realdata / "kitti-odom-00-excerpt")])
    assert result.exit_code == 0, result.output
    assert "kitti 00: 6 frames" in result.output
    assert "baseline = 0.5372 m" in result.output and "f = 718.86 px" in result.output
    assert "IMU: no IMU" in result.output


def test_synth_rejects_one_frame(runner: CliRunner, tmp_path: Path):
    result = runner.invoke(main, ["synth", "--out", str(tmp_path / "s"), "--frames", "1"])
    assert result.exit_code == 1
    assert result.output.strip() == "error: frames must be at least 2"
    assert not (tmp_path / "s").exists()


def test_synth_then_info_smoke(runner: CliRunner, tmp_path: Path):
    args = [
        "synth",
        "--out",
        str(tmp_path / "s"),
        "--frames",
        "3",
        "--width",
        "160",
        "--height",
        "96",
        "--fx",
        "100",
        "--fy",
        "100",
        "--cx",
        "80",
        "--cy",
        "48",
        "--moving",
        "1",
        "--seed",
        "3",
    ]
    result = runner.invoke(main, args)
    assert result.exit_code == 0, result.output
    assert "frames             3 at 160x96, 10 Hz" in result.output
    assert "moving objects     1 " in result.output
    result = runner.invoke(main, ["info", "synthetic", "--root", str(tmp_path), "--seq", "s"])
    assert result.exit_code == 0, result.output
    assert "synthetic s: 3 frames" in result.output and "160x96, f = 100.00 px" in result.output
    assert "IMU: 100 Hz raw oxts" in result.output
