"""The labelling config tree loads without open3d: reading a config pulls in no registration backend."""

from __future__ import annotations

import json
import subprocess
import sys


def test_loading_a_config_imports_neither_open3d_nor_kiss_icp():
    code = "import json, sys\nimport labelgen.config as c\nc.load_config()\nprint(json.dumps(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    loaded = json.loads(out.stdout)
    assert "labelgen.stages.registration_config" in loaded  # the check sees the config it is meant to police
    assert not [m for m in loaded if m.split(".")[0] in ("open3d", "kiss_icp")]
