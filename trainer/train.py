"""Training: ``train(config)`` streams shard windows into DeepVIO and optimises L = L_flow + L_IMU + L_VIO.

Counted in optimiser steps (``config.steps``, or ``epochs`` passes over the
training windows), so that every distributed rank takes the same number of
steps. One process on CPU or one GPU; several through ``torchrun``
(DistributedDataParallel; gloo on CPU, nccl on CUDA), shards divided among
ranks and loader workers. Checkpoints (trainer.checkpoint) carry everything
needed to continue a run exactly: ``train(config, resume=path)``.
Outputs in ``config.out``: config.json, metrics.csv, tb/ (TensorBoard),
last.pt and best.pt (lowest validation loss).
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.distributed as dist
from torch.utils.data import DataLoader

from labelgen.core.selection import parse_selection
from labelgen.shards import find_shards, read_info
from trainer import checkpoint
from trainer.config import TrainConfig, from_dict, replace
from trainer.data import ShardWindows, check_shards, check_supervision, shard_channels
from trainer.errors import CheckpointError, DataError, DeviceError
from trainer.guard import check_finite_loss, check_finite_weights
from trainer.losses import deepvio_loss
from trainer.models import DeepVIO, ModelConfig
from trainer.stats import Statistics, mean_label_motion, training_statistics
from trainer.streams import StreamBatches, StreamState
from trainer.train_log import RunLog, forecast

log = logging.getLogger(__name__)
FORECAST_STEPS = 3  # timed steps after the first before the run says how long it will take
BATCH_KEYS = ("frames", "imu", "imu_valid", "flow", "flow_valid", "se3", "valid_pair")


@dataclass(frozen=True)
class Result:
    """What a run ended with: steps taken, last training terms, best validation loss, checkpoint paths."""

    steps: int
    train: dict[str, float]
    best_val: float
    last: Path
    best: Path | None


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


def resolve(config: TrainConfig, device: torch.device, shards) -> TrainConfig:
    """The run's settings left to the run made concrete (recorded in config.json and the checkpoints):
    model.in_channels 0 -> the shards' (2 grey, 6 RGB), precision auto and data.workers -1 -> the device's."""
    model, data = config.model, config.data
    if model.in_channels == 0:
        model = dataclasses.replace(model, in_channels=shard_channels(shards))
        kind = "grey" if model.in_channels == 2 else "RGB"
        log.info("model.in_channels %d, as the shards' pairs (%s)", model.in_channels, kind)
    if data.workers < 0:
        data = dataclasses.replace(data, workers=resolve_workers(data.workers, device))
    precision = resolve_precision(config.precision, device)
    if (precision, data.workers) != (config.precision, config.data.workers):
        log.info("%s: precision %s, %d loader workers", device, precision, data.workers)
    return replace(config, model=model, data=data, precision=precision)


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


def loss_terms(
    model, batch: dict, config: TrainConfig, device: torch.device, state: StreamState | None = None
) -> dict[str, torch.Tensor]:
    """Forward one batch of windows (on device) and return the loss terms (float32).

    state: the streams' carried state (data.carry_state): read before the forward, updated after it."""
    bias, hidden = state.take(batch, device) if state is not None else (None, None)
    with autocast(config, device):
        out = model(batch["frames"], batch["imu"] if config.model.use_imu else None, bias, hidden)
    if state is not None:
        state.put(batch, out)
    out = {k: _float(v) for k, v in out.items()}
    return deepvio_loss(
        out, batch["flow"], batch["flow_valid"], batch["se3"], batch["valid_pair"], config.loss, batch["imu_valid"]
    )


def _float(value):
    if isinstance(value, torch.Tensor) and value.is_floating_point():
        return value.float()
    if isinstance(value, list):
        return [_float(v) for v in value]
    return value


def lr_factor(config: TrainConfig, total: int):
    """Step -> learning-rate multiplier: constant, or cosine from lr to lr_min over the run."""
    if config.schedule == "constant":
        return lambda step: 1.0
    floor = config.lr_min / config.lr
    return lambda step: floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * min(step, total) / max(total, 1)))


def train_windows(shards, config: TrainConfig) -> int:
    """Training windows estimated from the shards' record counts (no shard is read in full)."""
    records = sum(read_info(p).records for p in shards)
    return max(1, int(records // config.data.window * (1 - config.data.val_fraction)))


def total_steps(shards, config: TrainConfig, world: int) -> int:
    if config.steps:
        return config.steps
    return config.epochs * max(1, math.ceil(train_windows(shards, config) / (config.batch_size * world)))


def build(config: TrainConfig, ctx: Context, total: int, stats: Statistics | None = None):
    """Model (wrapped in DDP when distributed), optimizer, LR scheduler and gradient scaler.

    stats: training-data statistics for the model's input and output scaling (config.model.normalise)."""
    torch.manual_seed(config.seed)  # the same initial weights in every rank
    model = DeepVIO(config.model)
    if stats is not None:
        model.set_statistics(
            stats.imu_mean, stats.imu_std, stats.se3_mean, stats.se3_std, stats.preintegration, stats.pair_intervals
        )
    model = model.to(ctx.device)
    if config.init_encoder:
        loaded = checkpoint.load_encoder_weights(model, Path(config.init_encoder))
        if ctx.main:
            log.info("%s", loaded.summary())
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lr_factor(config, total))
    scaler = torch.amp.GradScaler(ctx.device.type, enabled=resolve_precision(config.precision, ctx.device) == "fp16")
    if ctx.world > 1:
        ids = [ctx.device.index] if ctx.device.type == "cuda" else None
        model = torch.nn.parallel.DistributedDataParallel(model, device_ids=ids)
    return model, optimizer, scheduler, scaler


def loaders(config: TrainConfig, ctx: Context, shards, start: int):
    """The repeating training loader (resumed after `start` steps) and the validation dataset."""
    size = (config.model.width, config.model.height)
    common = dict(shards=shards, config=config.data, size=size, seed=config.seed, rank=ctx.rank, world=ctx.world)
    train_set = ShardWindows(
        **common, split="train", shuffle=True, repeat=True, skip_batches=start, batch_size=config.batch_size
    )
    val_set = ShardWindows(**common, split="val", shuffle=False)
    generator = torch.Generator().manual_seed(config.seed)  # keeps the loader off the global RNG
    if config.data.carry_state:  # whole batches of streams (trainer.streams)
        train_set = StreamBatches(
            shards, config.data, size, config.batch_size, config.seed, ctx.rank, ctx.world, skip_batches=start
        )
    loader = DataLoader(
        train_set,
        batch_size=None if config.data.carry_state else config.batch_size,
        num_workers=config.data.workers,
        generator=generator,
        pin_memory=ctx.device.type == "cuda",
        persistent_workers=False,
    )
    return loader, val_set


def validate(model, val_set: ShardWindows, config: TrainConfig, ctx: Context) -> dict[str, float]:
    """Mean loss terms over the validation windows (all ranks' shares pooled); {} without windows."""
    was = model.training
    model.eval()
    sums: dict[str, float] = {}
    count = 0
    with torch.no_grad():
        pin = ctx.device.type == "cuda"
        for batch in DataLoader(val_set, batch_size=config.batch_size, num_workers=0, pin_memory=pin):
            terms = loss_terms(model, to_device(batch, ctx.device), config, ctx.device)
            n = len(batch["frames"])
            for k, v in terms.items():
                sums[k] = sums.get(k, 0.0) + float(v) * n
            count += n
    model.train(was)
    if ctx.world > 1:
        gathered = [None] * ctx.world
        dist.all_gather_object(gathered, (sums, count))
        sums = {k: sum(s.get(k, 0.0) for s, _ in gathered) for k in gathered[0][0]}
        count = sum(c for _, c in gathered)
    return {k: v / count for k, v in sums.items()} if count else {}


def train(config: TrainConfig, resume: Path | None = None, until: int | None = None) -> Result:
    """Train as configured (or continue the run in checkpoint `resume`); returns the Result on every rank.

    until: stop (with a checkpoint) once this step is reached, e.g. to split a run over time-limited jobs;
    the learning-rate schedule still follows the configured length.
    """
    ctx = setup(config)
    out = Path(config.out)
    shards = find_shards(config.labels, parse_selection(config.sequences) if config.sequences else None)
    if not shards:
        raise DataError("no label shards selected")
    config = resolve(config, ctx.device, shards)
    check_shards(shards, config.model.use_imu, config.model.in_channels)
    check_supervision(shards)
    total = total_steps(shards, config, ctx.world)
    stats = training_statistics(shards, config.data.flip)
    if ctx.main:
        log.info("training statistics: %s", stats.to_dict())
    extra = {  # for evaluation's baselines (constant velocity, gyro + constant speed)
        "mean_motion": mean_label_motion(shards).tolist(),
        "statistics": stats.to_dict(),
    }
    model, optimizer, scheduler, scaler = build(config, ctx, total, stats if config.model.normalise else None)
    core = model.module if ctx.world > 1 else model
    if config.compile:
        model = torch.compile(model)  # the same parameters; checkpoints keep saving `core`
    step, best = 0, math.inf
    streams = StreamState() if config.data.carry_state else None
    if resume is not None:
        step, best = restore(Path(resume), config, ctx, core, optimizer, scheduler, scaler, streams)
    else:
        torch.manual_seed(config.seed + 1000 * (ctx.rank + 1))  # dropout differs between ranks
    loader, val_set = loaders(config, ctx, shards, step)
    steps_per_epoch = max(1, total // config.epochs) if not config.steps else max(1, total)
    val_every = config.val_every or steps_per_epoch
    ckpt_every = config.checkpoint_every or steps_per_epoch
    run_log = RunLog(out, config.to_dict(), enabled=ctx.main)
    last_terms: dict[str, float] = {}
    last_val: dict[str, float] = {}
    model.train()
    started, batches, first = time.perf_counter(), iter(loader), step
    stop = total if until is None else min(until, total)
    timed = None  # (step, time) once the first step (loader start-up, warm-up) is over
    while step < stop:
        batch = to_device(next(batches), ctx.device)
        terms = optimise(model, batch, config, ctx, optimizer, scaler, streams)
        scheduler.step()
        step += 1
        if timed is None:
            timed = (step, time.perf_counter())
        elif step == timed[0] + FORECAST_STEPS and ctx.main:
            pace = (time.perf_counter() - timed[1]) / FORECAST_STEPS
            forecast(total - step, pace, ctx.device, config.preset)
        last_terms = {k: float(v) for k, v in terms.items()}
        check_finite_loss(last_terms, step, out / "last.pt", with_grad_norm=config.precision != "fp16")
        if step % config.log_every == 0 or step == total:
            rate = step_rate(started, step, resume is not None)
            eta = (stop - step) * (time.perf_counter() - started) / (step - first)  # s, at this process's pace
            values = {**last_terms, "lr": scheduler.get_last_lr()[0], "steps_per_s": rate}
            run_log.write(step, "train", values, total=total, eta_s=eta)
        if step % val_every == 0 or step == total:
            val = validate(model, val_set, config, ctx)
            if val:
                run_log.write(step, "val", val, total=total)
                last_val = val
            if val and val["total"] < best:  # the same on every rank: validation is pooled
                best = val["total"]
                save(out / "best.pt", config, core, optimizer, scheduler, scaler, step, best, ctx, streams, **extra)
        if step % ckpt_every == 0 or step in (total, stop):
            save(out / "last.pt", config, core, optimizer, scheduler, scaler, step, best, ctx, streams, **extra)
    final = {f"train_{k}": v for k, v in last_terms.items()} | {f"val_{k}": v for k, v in last_val.items()}
    run_log.finish(step, final | {"best_val_total": best})
    run_log.close()
    if not math.isfinite(best) and ctx.main and step == total:
        log.warning(
            "no validation windows (data.val_fraction %s): best.pt is the last checkpoint", config.data.val_fraction
        )
        shutil.copyfile(out / "last.pt", out / "best.pt")
    best_path = out / "best.pt" if (out / "best.pt").is_file() else None
    return Result(step, last_terms, best, out / "last.pt", best_path)


def optimise(
    model, batch, config: TrainConfig, ctx: Context, optimizer, scaler, state: StreamState | None = None
) -> dict[str, torch.Tensor]:
    """One optimiser step on a batch; returns the loss terms (detached) plus the gradient norm."""
    terms = loss_terms(model, batch, config, ctx.device, state)
    optimizer.zero_grad(set_to_none=True)
    scaler.scale(terms["total"]).backward()
    scaler.unscale_(optimizer)
    params = [p for p in model.parameters() if p.grad is not None]
    clip = config.grad_clip if config.grad_clip > 0 else math.inf
    norm = torch.nn.utils.clip_grad_norm_(params, clip)
    scaler.step(optimizer)
    scaler.update()
    return {**{k: v.detach() for k, v in terms.items()}, "grad_norm": norm.detach()}


def step_rate(started: float, step: int, resumed: bool) -> float:
    elapsed = time.perf_counter() - started
    return float("nan") if resumed or elapsed <= 0 else step / elapsed


def gather_on_main(ctx: Context, value) -> list | None:
    """Every rank's `value` on rank 0, in rank order (None elsewhere); a collective: all ranks must call it."""
    if ctx.world == 1:
        return [value]
    gathered = [None] * ctx.world if ctx.main else None
    dist.gather_object(value, gathered, dst=0)
    return gathered


def gather_rng(ctx: Context) -> list[dict] | None:
    """Every rank's RNG states on rank 0 (None elsewhere)."""
    return gather_on_main(ctx, checkpoint.rng_states())


def save(
    path: Path,
    config,
    model,
    optimizer,
    scheduler,
    scaler,
    step: int,
    best: float,
    ctx: Context,
    streams: StreamState | None = None,
    **extra,
) -> None:
    """Write a checkpoint from rank 0 (every rank takes part in gathering the RNG and stream states)."""
    check_finite_weights(model, step, path)  # in every rank: their weights are the same
    rng = gather_rng(ctx)
    stream_states = gather_streams(ctx, streams)
    if not ctx.main:
        return
    checkpoint.save(
        path,
        model_config=config.model.to_dict(),
        train_config=config.to_dict(),
        model=model.state_dict(),
        optimizer=optimizer.state_dict(),
        scheduler=scheduler.state_dict(),
        scaler=scaler.state_dict(),
        step=step,
        best_val=best,
        rng=rng,
        world=ctx.world,
        streams=stream_states,
        **extra,
    )


def gather_streams(ctx: Context, streams: StreamState | None) -> list[dict] | None:
    """Every rank's carried stream states on rank 0 (a collective); None without streams."""
    return None if streams is None else gather_on_main(ctx, streams.to_dict())


def restore(
    path: Path, config: TrainConfig, ctx: Context, model, optimizer, scheduler, scaler, streams=None
) -> tuple[int, float]:
    """Load a checkpoint into the run's objects (and the carried stream states); returns (step, best loss)."""
    ckpt = checkpoint.load(path, map_location=ctx.device)
    checkpoint.require_resumable(ckpt, path)
    if ModelConfig.from_dict(ckpt["model_config"]) != config.model:
        raise CheckpointError(f"{path}: the checkpoint's model config differs from this run's")
    if ckpt["world"] != ctx.world:
        raise CheckpointError(f"{path}: written by {ckpt['world']} processes, resuming with {ctx.world}")
    model.load_state_dict(ckpt["model"])
    optimizer.load_state_dict(ckpt["optimizer"])
    scheduler.load_state_dict(ckpt["scheduler"])
    scaler.load_state_dict(ckpt["scaler"])
    checkpoint.set_rng_states(ckpt["rng"][ctx.rank])
    if streams is not None and ckpt.get("streams"):
        streams.states = StreamState.from_dict(ckpt["streams"][ctx.rank]).states
    return int(ckpt["step"]), float(ckpt["best_val"])


def config_of_checkpoint(path: Path) -> TrainConfig:
    """The training config a checkpoint was written with (for ``--resume`` without ``--config``)."""
    return from_dict(checkpoint.load(path)["train_config"])
