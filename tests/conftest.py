"""Shared fixtures: the real-data folder (DEEPVIO_REALDATA) and seeded synthetic data."""

from __future__ import annotations

import os
from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def realdata() -> Path:
    """Root of the real test data; skips the test with a reason when unset."""
    value = os.environ.get("DEEPVIO_REALDATA")
    if not value:
        pytest.skip("DEEPVIO_REALDATA is not set: real-data tests need the shared realdata folder")
    root = Path(value)
    if not root.is_dir():
        pytest.skip(f"DEEPVIO_REALDATA={value} is not a folder")
    return root


@pytest.fixture(scope="session")
def render_street():
    """render_street(folder, frames, moving=2, seed=9) renders a small synthetic street in the KITTI
    odometry layout (496x150, KITTI's intrinsics scaled down; IMU and ground truth) into folder."""
    from labelgen.synth.config import SynthConfig
    from labelgen.synth.sequence import render_sequence

    def render(folder: Path, frames: int, moving: int = 2, seed: int = 9) -> Path:
        camera = {"width": 496, "height": 150, "fx": 287.5, "fy": 287.5, "cx": 242.9, "cy": 74.1}
        render_sequence(SynthConfig.preset("kitti", frames=frames, moving=moving, seed=seed, **camera), folder)
        return folder

    return render


@pytest.fixture(scope="session")
def trainer_labels(tmp_path_factory, render_street) -> Path:
    """Label shards of a small rendered KITTI-like sequence: 8 pairs at 320x128 (ModelConfig.small),
    grey, with IMU and ground truth, in 2 shards of 4 pairs."""
    from click.testing import CliRunner

    from labelgen.cli import main

    root = tmp_path_factory.mktemp("trainer_labels")
    render_street(root / "data" / "s", frames=9, moving=1, seed=5)
    args = ["synthetic", "--root", str(root / "data"), "--out", str(root / "labels"), "--shard-size", "4", "-j", "1"]
    result = CliRunner().invoke(main, [*args, "--width", "320", "--height", "128"])
    assert result.exit_code == 0, result.output
    return root / "labels"
