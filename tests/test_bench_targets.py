"""bench/targets.py: the trained figures against the recipe's targets, with a failing exit on a miss."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "bench" / "targets.py"


def _metrics(tmp_path: Path, **models: tuple[float, float]) -> Path:
    tables = {
        name: {"deepvio": {"sequences": {"heldout": {"t_rel": t, "r_rel": r, "segments": 10}}}}
        for name, (t, r) in models.items()
    }
    path = tmp_path / "metrics.json"
    path.write_text(json.dumps({"tables": tables}))
    return path


def _run(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *map(str, args)], capture_output=True, text=True)


def test_targets_met_and_missed(tmp_path):
    ok = _run(_metrics(tmp_path, good=(4.2, 1.4)), "--seq", "heldout", "--t-rel", 5, "--r-rel", 3)
    assert ok.returncode == 0 and "met: good on heldout: t_rel 4.20 %" in ok.stdout
    bad = _run(_metrics(tmp_path, good=(4.2, 1.4), rot=(4.9, 3.2)), "--seq", "heldout", "--t-rel", 5, "--r-rel", 3)
    assert bad.returncode == 1 and "MISSED: rot on heldout" in bad.stdout


def test_targets_name_a_missing_sequence_or_file(tmp_path):
    seq = _run(_metrics(tmp_path, good=(4.2, 1.4)), "--seq", "09", "--t-rel", 5, "--r-rel", 3)
    assert seq.returncode == 1 and "'09' is not in the evaluation (found heldout)" in seq.stderr
    gone = _run(tmp_path / "none.json", "--seq", "heldout", "--t-rel", 5, "--r-rel", 3)
    assert gone.returncode == 1 and "no such metrics file" in gone.stderr
