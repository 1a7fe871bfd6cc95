"""DESIGN's one-way arrows: the trainer uses labelgen's shards, core and eval only (no open3d, no reader),
plus labelgen.console, the progress and verbosity conventions both programs share (stdlib, click, tqdm)."""

from __future__ import annotations

import json
import subprocess
import sys

ALLOWED = ("labelgen", "labelgen.errors", "labelgen.console", "labelgen.core", "labelgen.eval", "labelgen.shards")


def loaded_after(*modules: str) -> list[str]:
    """Names in sys.modules after importing modules in a fresh interpreter."""
    code = f"import json, sys\nimport {', '.join(modules)}\nprint(json.dumps(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


def test_trainer_loads_neither_open3d_nor_readers():
    loaded = loaded_after("trainer.train", "trainer.data", "trainer.evaluate", "trainer.report", "trainer.cli")
    assert not [m for m in loaded if m.split(".")[0] in ("open3d", "kiss_icp")]
    labelgen = [m for m in loaded if m.split(".")[0] == "labelgen"]
    wrong = [m for m in labelgen if m not in ALLOWED and not m.startswith(tuple(a + "." for a in ALLOWED[2:]))]
    assert not wrong, f"the trainer loads {wrong}"
    assert "labelgen.shards" in labelgen  # the check sees the imports it is meant to police


def test_the_check_sees_a_wrong_arrow():
    assert "open3d" in loaded_after("labelgen.pipeline")


def test_metrics_and_report_are_numpy_only():
    loaded = loaded_after("trainer.metrics", "trainer.report")
    assert "trainer.metrics" in loaded and "torch" not in loaded
