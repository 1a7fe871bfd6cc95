"""Helpers shared by the trainer tests: a small CPU run on the fixture labels, parameter vectors."""

from __future__ import annotations

import torch


def small_config(labels, out, **top) -> dict:
    """A small CPU run on the fixture labels (grey pairs, 320x128)."""
    base = dict(
        labels=[str(labels)],
        sequences="",
        out=str(out),
        preset="small",
        model={"in_channels": 2},
        batch_size=2,
        steps=4,
        lr=1e-3,
        schedule="cosine",
        log_every=1,
        data={"window": 2, "workers": 0, "val_fraction": 0.0},
    )
    return {**base, **top}


def params(model) -> torch.Tensor:
    return torch.cat([p.detach().flatten() for p in model.state_dict().values() if p.is_floating_point()])
