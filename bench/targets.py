"""Check trained figures against targets: the model's t_rel / r_rel on one sequence of a `trainer eval`.

    python bench/targets.py runs/synth/eval/metrics.json --seq heldout --t-rel 5 --r-rel 3

prints one line per model (devkit t_rel %, r_rel deg/100 m of its 'deepvio' method on that sequence)
with the target beside it, and exits 1 when any model misses a target.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def misses(metrics: dict, sequence: str, t_rel: float, r_rel: float) -> list[str]:
    """Print each model's figures against the targets; return the lines of the models that miss."""
    missed = []
    for model, table in metrics["tables"].items():
        seqs = table["deepvio"]["sequences"]
        if sequence not in seqs:
            raise SystemExit(f"sequence {sequence!r} is not in the evaluation (found {', '.join(seqs)})")
        t, r = seqs[sequence]["t_rel"], seqs[sequence]["r_rel"]
        ok = t <= t_rel and r <= r_rel
        line = f"{model} on {sequence}: t_rel {t:.2f} % (target <= {t_rel:g}), "
        line += f"r_rel {r:.2f} deg/100 m (target <= {r_rel:g})"
        print(f"{'met' if ok else 'MISSED'}: {line}")
        if not ok:
            missed.append(line)
    return missed


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("metrics", type=Path, help="metrics.json written by trainer eval")
    parser.add_argument("--seq", required=True, help="sequence to check, e.g. heldout")
    parser.add_argument("--t-rel", type=float, required=True, help="target t_rel, %% of distance")
    parser.add_argument("--r-rel", type=float, required=True, help="target r_rel, deg/100 m")
    args = parser.parse_args(argv)
    if not args.metrics.is_file():
        raise SystemExit(f"{args.metrics}: no such metrics file (run trainer eval first)")
    return 1 if misses(json.loads(args.metrics.read_text()), args.seq, args.t_rel, args.r_rel) else 0


if __name__ == "__main__":
    sys.exit(main())
