"""Fixtures of the label-stage tests: a small rendered street with exact ground truth."""

from __future__ import annotations

import pytest

from labelgen.readers import open_sequence
from labelgen.synth.config import SynthConfig
from labelgen.synth.sequence import render_sequence


@pytest.fixture(scope="module")
def street(tmp_path_factory):
    root = tmp_path_factory.mktemp("stages")
    cfg = SynthConfig.preset(
        "kitti", frames=3, width=414, height=126, fx=239.6, fy=239.6, cx=202.4, cy=61.7, moving=3, seed=11
    )
    render_sequence(cfg, root / "s")
    return open_sequence("synthetic", root, "s")
