"""The labelgen command line: help texts, one-line errors, info on real data, a synth smoke run."""

from __future__ import annotations

import os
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
        "-j",
        "1",
    ]
    result = runner.invoke(main, args)
    assert result.exit_code == 0, result.output
    assert "frames             3 at 160x96, 10 Hz" in result.output
    assert "moving objects     1 " in result.output
    result = runner.invoke(main, ["info", "synthetic", "--root", str(tmp_path), "--seq", "s"])
    assert result.exit_code == 0, result.output
    assert "synthetic s: 3 frames" in result.output and "160x96, f = 100.00 px" in result.output
    assert "IMU: 100 Hz raw oxts" in result.output


def test_labelling_without_data_says_where_to_put_it(runner: CliRunner, tmp_path: Path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # a fresh checkout: no datasets/kitti, no datasets/euroc
    for command, root, section in (("kitti", "datasets/kitti", "KITTI odometry"), ("euroc", "datasets/euroc", "EuRoC")):
        result = runner.invoke(main, [command, "--seq", "00-08" if command == "kitti" else "MH_01_easy"])
        assert result.exit_code == 1, result.output
        (line,) = result.output.strip().splitlines()
        assert line.startswith(f"error: {root}: no such folder: put the ") and "datasets/README.md" in line
        assert f'under "{section}' in line
    assert not (tmp_path / "labels").exists()


def test_info_reads_the_documented_roots_and_the_kitti_raw_one_where_it_exists(runner, realdata, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "datasets").mkdir()
    (tmp_path / "datasets" / "kitti").symlink_to(realdata / "kitti-odom-00-excerpt")
    without = runner.invoke(main, ["info", "kitti"])
    assert without.exit_code == 0, without.output
    assert "kitti 00: 6 frames" in without.output and "no KITTI raw folder given" in without.output
    (tmp_path / "datasets" / "kitti_raw").mkdir()  # now used for the IMU: 00's drive is not in it
    with_raw = runner.invoke(main, ["info", "kitti"])
    assert with_raw.exit_code == 0, with_raw.output
    assert "kitti 00: 6 frames" in with_raw.output and "no KITTI raw folder given" not in with_raw.output


def test_workers_default_to_the_cores_this_process_may_use(runner: CliRunner, monkeypatch):
    from labelgen.cli_options import available_cores

    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 3, 5}, raising=False)
    assert available_cores() == 3
    monkeypatch.undo()
    for command in ("kitti", "euroc", "synthetic", "synth"):
        result = runner.invoke(main, [command, "--help"], terminal_width=200)
        assert f"[default: {cores}; x>=1]" in result.output, command


def test_labelling_reads_and_writes_the_documented_folders_by_default(runner: CliRunner, tmp_path: Path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    camera = ["--width", "320", "--height", "96", "--fx", "200", "--fy", "200", "--cx", "160", "--cy", "48"]
    rendered = runner.invoke(main, ["synth", "--out", "datasets/synthetic/s", *camera, "--frames", "3", "-j", "1"])
    assert rendered.exit_code == 0, rendered.output
    result = runner.invoke(main, ["synthetic", "-j", "1", "--width", "320", "--height", "96"])
    assert result.exit_code == 0, result.output
    assert "shards and manifest in labels/synthetic" in result.output
    assert (tmp_path / "labels" / "synthetic" / "manifest.json").is_file()
