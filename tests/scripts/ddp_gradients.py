"""Run under torchrun (2 processes, gloo): DDP-averaged gradients of half batches against one process's
gradients of the whole batch. Rank 0 writes {dtype: max abs difference, max abs gradient} as JSON to argv[1].

Dropout is off (each rank would draw its own masks). Every pair and label pixel is valid, so each
half has the same number of valid terms and the average of the halves' means is the whole batch's mean.
"""

from __future__ import annotations

import copy
import json
import sys

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel

from trainer.losses import deepvio_loss
from trainer.models import DeepVIO, ModelConfig


def batch(B: int, T: int, dtype: torch.dtype) -> dict:
    g = torch.Generator().manual_seed(1)
    return dict(
        frames=torch.randn(B, T, 2, 128, 320, generator=g, dtype=dtype),
        imu=torch.randn(B, T, 11, 6, generator=g, dtype=dtype),
        flow=3 * torch.randn(B, T, 2, 128, 320, generator=g, dtype=dtype),
        flow_valid=torch.ones(B, T, 128, 320, dtype=torch.bool),
        se3=0.1 * torch.randn(B, T, 6, generator=g, dtype=dtype),
        valid_pair=torch.ones(B, T, dtype=torch.bool),
    )


def gradients(model, part: dict) -> torch.Tensor:
    out = model(part["frames"], part["imu"])
    loss = deepvio_loss(out, part["flow"], part["flow_valid"], part["se3"], part["valid_pair"])["total"]
    model.zero_grad()
    loss.backward()
    return torch.cat([p.grad.flatten() for p in model.parameters()])


def compare(dtype: torch.dtype, rank: int, world: int) -> tuple[float, float] | None:
    torch.manual_seed(0)
    model = DeepVIO(ModelConfig.small(in_channels=2, lstm_dropout=0.0, fusion_dropout=0.0)).to(dtype)
    single = copy.deepcopy(model)
    data, B = batch(4, 2, dtype), 4
    half = {k: v[rank * B // world : (rank + 1) * B // world] for k, v in data.items()}
    averaged = gradients(DistributedDataParallel(model), half)
    if rank != 0:
        return None
    whole = gradients(single, data)
    return float((averaged - whole).abs().max()), float(whole.abs().max())


def main() -> None:
    dist.init_process_group("gloo")
    rank, world = dist.get_rank(), dist.get_world_size()
    result = {str(dtype): compare(dtype, rank, world) for dtype in (torch.float32, torch.float64)}
    if rank == 0:
        with open(sys.argv[1], "w") as f:
            json.dump({"world": world, **result}, f)
    dist.destroy_process_group()


if __name__ == "__main__":
    main()
