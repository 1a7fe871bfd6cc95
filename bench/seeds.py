"""Mean and spread over seeds: every model of one `trainer eval` metrics.json is taken as one seed.

    python bench/seeds.py runs/demo/seeds/metrics.json

prints, per method, the mean t_rel / r_rel over sequences of each model, their mean, standard
deviation and the spread of t_rel relative to its mean (the issue's reproducibility figure).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np


def seed_table(metrics: dict) -> dict[str, dict[str, list[float]]]:
    """method -> {"t_rel": [per model], "r_rel": [per model]} from a metrics.json summary."""
    out: dict[str, dict[str, list[float]]] = {}
    for table in metrics["tables"].values():
        for method, figures in table.items():
            row = out.setdefault(method, {"t_rel": [], "r_rel": []})
            row["t_rel"].append(figures["mean"]["t_rel"])
            row["r_rel"].append(figures["mean"]["r_rel"])
    return out


def main(path: str) -> None:
    metrics = json.loads(Path(path).read_text())
    print(f"{len(metrics['tables'])} seeds: {', '.join(metrics['tables'])}")
    print("| method | t_rel % mean +- std | r_rel deg/100 m mean +- std | t_rel std / mean |")
    print("|---|---|---|---|")
    for method, row in seed_table(metrics).items():
        t, r = np.asarray(row["t_rel"]), np.asarray(row["r_rel"])
        spread = t.std(ddof=1) / t.mean() if len(t) > 1 and t.mean() else float("nan")
        print(f"| {method} | {t.mean():.2f} +- {t.std(ddof=1) if len(t) > 1 else 0:.2f} | "
              f"{r.mean():.2f} +- {r.std(ddof=1) if len(r) > 1 else 0:.2f} | {spread:.1%} |")  # fmt: skip


if __name__ == "__main__":
    main(*sys.argv[1:])
