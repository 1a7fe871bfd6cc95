"""The Makefile's user-facing verbs that can be checked without installing anything."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.parametrize(
    ("labels", "hint"),
    [
        (None, "labelgen kitti --seq 00-08 (reads datasets/kitti"),
        ("labels/euroc", "labelgen euroc (reads datasets/euroc"),
        ("labels/mine", "labelgen kitti|euroc|synthetic --out labels/mine"),
    ],
)
def test_make_train_without_labels_names_the_labelgen_command(tmp_path, labels, hint):
    if shutil.which("make") is None:
        pytest.skip("make is not installed")
    env = {k: v for k, v in os.environ.items() if not k.startswith("MAKE")}
    args = ["make", "-s", "-f", str(ROOT / "Makefile"), "train", *([f"LABELS={labels}"] if labels else [])]
    result = subprocess.run(args, cwd=tmp_path, capture_output=True, text=True, env=env, timeout=30)
    assert result.returncode != 0
    expected = f"{labels or 'labels/kitti'}: no labels yet; make them first with: {hint}"
    assert expected in result.stderr
    assert not (tmp_path / ".venv").exists()  # it stops before setting anything up
