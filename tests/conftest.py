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
def trainer_labels(tmp_path_factory) -> Path:
    """Label shards of a small rendered KITTI-like sequence: 8 pairs at 320x128 (ModelConfig.small),
    grey, with IMU and ground truth, in 2 shards of 4 pairs."""
    from click.testing import CliRunner

    from labelgen.cli import main
    from labelgen.synth.config import SynthConfig
    from labelgen.synth.sequence import render_sequence

    root = tmp_path_factory.mktemp("trainer_labels")
    cfg = SynthConfig.preset(
        "kitti", frames=9, width=496, height=150, fx=287.5, fy=287.5, cx=242.9, cy=74.1, moving=1, seed=5
    )
    render_sequence(cfg, root / "data" / "s")
    args = ["synthetic", "--root", str(root / "data"), "--out", str(root / "labels"), "--shard-size", "4", "-j", "1"]
    result = CliRunner().invoke(main, [*args, "--width", "320", "--height", "128"])
    assert result.exit_code == 0, result.output
    return root / "labels"
