"""bench/gpu.sh's CPU dry run (--device cpu: the small network at 128x64 on tiny frames) prints every
figure the GPU check prints, within its time limit."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_gpu_check_dry_run_on_the_cpu_prints_every_figure(tmp_path):
    env = {**os.environ, "PY": sys.executable, "BENCH_DATA": str(tmp_path), "PYTHONPATH": str(ROOT)}
    result = subprocess.run(
        ["bash", str(ROOT / "bench" / "gpu.sh"), "--device", "cpu"],
        capture_output=True, text=True, env=env, timeout=600,
    )  # fmt: skip
    out = result.stdout
    assert result.returncode == 0, out + result.stderr
    for precision in ("fp32", "bf16"):
        assert f"train cpu {precision}: batch 2 at 128x64," in out and "steps/s" in out and "pairs/s" in out
    assert "peak memory" in out and "loader alone: 2 workers at 128x64:" in out
    assert "bottleneck: " in out and "ms per frame (median of 3 calls, batch 1)" in out
