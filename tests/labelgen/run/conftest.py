"""The rendered street the run tests label, its -j 1 reference runs, and the street without ground truth."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import pytest
from labelling import config, label_without_truth

from labelgen.run import label_dataset


@pytest.fixture(scope="session")
def rendered(render_street) -> Path:
    """The rendered street: 7 KITTI-like frames (6 pairs) at data/s, in a folder other users may read."""
    root = Path(tempfile.mkdtemp(prefix="labelgen-run-"))
    root.chmod(0o755)  # the non-root test of test_faults reads it as another user
    render_street(root / "data" / "s", frames=7)
    yield root
    shutil.rmtree(root, ignore_errors=True)


@pytest.fixture(scope="session")
def reference_run(rendered, tmp_path_factory):
    """reference_run(**overrides): the output folder of a -j 1 run of the rendered with config(**overrides)
    (each shard labelled in one pass), made once per overrides."""
    made = {}

    def get(**overrides) -> Path:
        key = tuple(sorted(overrides.items()))
        if key not in made:
            made[key] = tmp_path_factory.mktemp("reference")
            label_dataset("synthetic", rendered / "data", made[key], config=config(**overrides), workers=1)
        return made[key]

    return get


@pytest.fixture(scope="session")
def reference(reference_run) -> Path:
    """The -j 1 run of the rendered as the CLI labels it with labelling.ARGS (shards of 2 pairs)."""
    return reference_run()


@pytest.fixture(scope="session")
def no_truth_street(tmp_path_factory, render_street) -> Path:
    """A 9-frame rendered in the KITTI odometry layout with its poses file removed: no ground truth."""
    root = tmp_path_factory.mktemp("no-truth") / "kitti"
    render_street(root, frames=9)
    (root / "poses" / "00.txt").unlink()
    return root


@pytest.fixture(scope="session")
def no_truth_reference(no_truth_street, tmp_path_factory) -> Path:
    """The -j 1 run of the rendered without ground truth (labelling.label_without_truth)."""
    out = tmp_path_factory.mktemp("no-truth-j1")
    label_without_truth(no_truth_street, out)
    return out
