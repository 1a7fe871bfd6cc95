"""Guards of a training run: labels that can supervise it, and losses and weights that stay finite.

A run on labels that labelgen rejected throughout would train on a loss of
exactly zero; a run whose loss turns NaN or infinite would go on writing
checkpoints of NaN weights. Both stop here with a message instead.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import torch

from labelgen.shards import iter_records, read_info
from labelgen.shards.manifest import read_manifest
from trainer.errors import DataError, DivergedError


def check_supervision(shards: Sequence[Path]) -> None:
    """DataError unless some pair of the shards is valid (labelgen rejects a pair with its flow and pose).

    Counts come from each folder's manifest where it lists the shard, else from reading the shard.
    """
    pairs, valid, pixels, reasons = 0, 0, 0.0, {}
    for path in shards:
        n, ok, px, why = _shard_counts(Path(path))
        pairs, valid, pixels = pairs + n, valid + ok, pixels + px
        for reason, count in why.items():
            reasons[reason] = reasons.get(reason, 0) + count
    if valid == 0:
        top = ", ".join(f"{reason} x{count}" for reason, count in sorted(reasons.items(), key=lambda kv: -kv[1])[:3])
        raise DataError(
            f"nothing to train on: 0 of {pairs} label pairs are valid and {round(pixels)} flow pixels are valid "
            f"(labelgen rejected every pair: {top or 'no reason given'}); see `labelgen inspect` on the labels"
        )


def _shard_counts(path: Path) -> tuple[int, int, float, dict[str, int]]:
    """(pairs, valid pairs, valid flow pixels, rejections by reason) of one shard."""
    manifest = read_manifest(path.parent)
    entry = None if manifest is None else manifest["shards"].get(path.name)
    if entry is not None and "stats" in entry:
        stats, size = entry["stats"], read_info(path).calibration["training_size"]
        rejected = sum(stats["rejected"].values())
        return stats["pairs"], stats["pairs"] - rejected, stats["coverage_sum"] * size[0] * size[1], stats["rejected"]
    pairs, valid, pixels, reasons = 0, 0, 0.0, {}
    for r in iter_records(path):
        pairs += 1
        if r.valid_pair:
            valid, pixels = valid + 1, pixels + float(r.valid.sum())
        else:
            reasons[r.reject_reason or "rejected"] = reasons.get(r.reject_reason or "rejected", 0) + 1
    return pairs, valid, pixels, reasons


def check_finite_loss(terms: dict[str, float], step: int, last: Path, with_grad_norm: bool = True) -> None:
    """DivergedError naming the step, the loss terms and the last good checkpoint when a term is not finite.

    with_grad_norm: also stop on a non-finite gradient norm (off for fp16, whose gradient scaler skips
    such steps itself). Under DistributedDataParallel the gradient norm is the same in every rank, so a
    NaN loss in one rank stops all of them at the same step.
    """
    checked = {k: v for k, v in terms.items() if with_grad_norm or k != "grad_norm"}
    if all(math.isfinite(v) for v in checked.values()):
        return
    shown = ", ".join(f"{k} {v:.4g}" for k, v in terms.items())
    good = last if last.is_file() else "none (no checkpoint was written yet)"
    raise DivergedError(
        f"step {step}: the loss is not finite ({shown}); the run stopped, its last good checkpoint is {good}. "
        "Lower lr, or check the loss weights and the labels"
    )


def check_finite_weights(model: torch.nn.Module, step: int, path: Path) -> None:
    """DivergedError when a weight is NaN or infinite: such a model is never saved over a good checkpoint."""
    bad = [name for name, p in model.named_parameters() if not torch.isfinite(p).all()]
    if bad:
        raise DivergedError(
            f"step {step}: {len(bad)} weight tensor(s) are NaN or infinite (first {bad[0]}); the run stopped "
            f"without writing {path}. Lower lr, or check the loss weights"
        )
