"""Where a training process runs: its distributed rank and world, its torch device, the precision and
loader workers left to the device (``auto``, ``-1``), autocast, and batches moved onto the device."""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

from trainer.config import TrainConfig
from trainer.errors import DeviceError

BATCH_KEYS = ("frames", "imu", "imu_valid", "flow", "flow_valid", "se3", "valid_pair")


@dataclass(frozen=True)
class Context:
    """Where this process runs: distributed rank and world size, and the torch device."""

    rank: int
    world: int
    device: torch.device

    @property
    def main(self) -> bool:
        return self.rank == 0


def setup(config: TrainConfig) -> Context:
    """Join the process group when started by torchrun; pick the device."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    device = resolve_device(config.device, local)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    if config.threads:
        torch.set_num_threads(config.threads)
    return Context(dist.get_rank() if world > 1 else 0, world, device)


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise DeviceError(f"device {name} asked for, but this torch build sees no CUDA device")
        return torch.device(name if ":" in name else f"cuda:{local_rank}")
    return torch.device("cpu")


def resolve_precision(name: str, device: torch.device) -> str:
    """'auto' -> bf16 on a CUDA device that supports it, else fp32; other names unchanged."""
    if name != "auto":
        return name
    return "bf16" if device.type == "cuda" and torch.cuda.is_bf16_supported() else "fp32"


def resolve_workers(workers: int, device: torch.device) -> int:
    """Loader processes per training process: -1 (auto) -> 2 on CPU (the training threads need the
    cores), on CUDA the cores this process may use (shared among the node's ranks) less one, at most 16."""
    if workers >= 0:
        return workers
    if device.type != "cuda":
        return 2
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    per_rank = cores // max(1, int(os.environ.get("LOCAL_WORLD_SIZE", "1")))
    return max(1, min(16, per_rank - 1))


def autocast(config: TrainConfig, device: torch.device):
    """The forward's autocast context for config.precision (bf16 on CPU or CUDA, fp16 on CUDA; auto as
    resolve_precision)."""
    precision = resolve_precision(config.precision, device)
    if precision == "fp32":
        return contextlib.nullcontext()
    if precision == "fp16" and device.type != "cuda":
        raise DeviceError("precision fp16 needs CUDA; use bf16 on CPU")
    dtype = torch.bfloat16 if precision == "bf16" else torch.float16
    return torch.autocast(device.type, dtype=dtype)


def to_device(batch: dict, device: torch.device) -> dict:
    """The batch's tensors on the device; stream ids and resets (trainer.streams) stay where they are."""
    moved = {k: batch[k].to(device, non_blocking=True) for k in BATCH_KEYS}
    return moved | {k: batch[k] for k in ("stream", "reset") if k in batch}
