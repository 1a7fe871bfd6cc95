"""Guards of the training loop: losses and weights that stay finite.

A run whose loss turns NaN or infinite would go on writing checkpoints of NaN
weights; it stops here with a message instead. (The checks of the shards
before a run are in :mod:`trainer.data`.)
"""

from __future__ import annotations

import math
from pathlib import Path

import torch

from trainer.errors import DivergedError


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
