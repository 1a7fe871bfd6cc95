"""Helpers shared by the labelgen and trainer tests: the one-line error of a command line, KITTI raw
timestamp files."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def one_line_error(result) -> str:
    """The error line of a failed command: exit code 1, no traceback, and the last line of the output
    starts with 'error: '. result: a click CliRunner result or a subprocess.CompletedProcess."""
    output = result.output if hasattr(result, "output") else result.stdout + result.stderr
    code = result.exit_code if hasattr(result, "exit_code") else result.returncode
    lines = output.strip().splitlines()
    assert code == 1 and "Traceback" not in output, output
    assert lines and lines[-1].startswith("error: "), output
    return lines[-1]


def write_stamps(path: Path, t_ns: np.ndarray) -> None:
    """A KITTI raw timestamps.txt: one 'YYYY-MM-DD hh:mm:ss.fffffffff' line per time t_ns (int64 ns)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    text = [str(np.datetime64(int(t), "ns")).replace("T", " ") for t in t_ns]
    path.write_text("\n".join(text) + "\n")
