"""Training logs: a CSV of every logged term and TensorBoard scalars, written by rank 0 only.

Other ranks get the same object with ``enabled=False``: it writes nothing,
so the training loop has no rank checks around logging.
"""

from __future__ import annotations

import csv
import json
import logging
import math
from pathlib import Path

from labelgen.console import format_eta

log = logging.getLogger(__name__)


class RunLog:
    """out/config.json once; out/metrics.csv (step, split, name, value rows) and out/tb/ event files."""

    def __init__(self, out: Path, config: dict, enabled: bool = True) -> None:
        self.enabled = enabled
        if not enabled:
            return
        from torch.utils.tensorboard import SummaryWriter

        out.mkdir(parents=True, exist_ok=True)
        (out / "config.json").write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")
        new = not (out / "metrics.csv").exists()
        self._file = open(out / "metrics.csv", "a", newline="")  # noqa: SIM115 (open for the run; appended on resume)
        self._csv = csv.writer(self._file)
        if new:
            self._csv.writerow(["step", "split", "name", "value"])
        self._tb = SummaryWriter(str(out / "tb"))

    def write(
        self, step: int, split: str, values: dict[str, float], total: int | None = None, eta_s: float | None = None
    ) -> None:
        """Log values of a step (the log line: 'step 50/800 train: total 0.81, ..., ETA 05:50')."""
        if not self.enabled:
            return
        for name, value in values.items():
            self._csv.writerow([step, split, name, f"{value:.6g}"])
            if math.isfinite(value):
                self._tb.add_scalar(f"{split}/{name}", value, step)
        self._file.flush()
        shown = ", ".join(f"{k} {v:.4g}" for k, v in values.items() if k in SHOWN)
        if eta_s is not None:
            shown += f", ETA {format_eta(eta_s)}"
        log.info("step %s %s: %s", step if total is None else f"{step}/{total}", split, shown)

    def close(self) -> None:
        if self.enabled:
            self._tb.close()
            self._file.close()


SHOWN = ("total", "flow", "imu", "vio", "lr", "steps_per_s")
