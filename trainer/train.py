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

from labelgen.core import se3 as np_se3
from labelgen.core.geometry import chain
from labelgen.core.selection import parse_selection
from labelgen.shards import find_shards, read_info
from trainer import checkpoint
from trainer.config import TrainConfig, from_dict, replace
from trainer.data import ShardWindows, check_shards, check_supervision, shard_channels
from trainer.device import Context, autocast, resolve_precision, resolve_workers, setup, to_device
from trainer.errors import DataError
from trainer.guard import check_finite_loss
from trainer.losses import deepvio_loss
from trainer.models import DeepVIO
from trainer.run_state import restore, save
from trainer.stats import Statistics, mean_label_motion, training_statistics
from trainer.streams import StreamBatches, StreamState
from trainer.train_log import RunLog, forecast

log = logging.getLogger(__name__)
FORECAST_STEPS = 3  # timed steps after the first before the run says how long it will take


@dataclass(frozen=True)
class Result:
    """What a run ended with: steps taken, last training terms, best validation loss, checkpoint paths."""

    steps: int
    train: dict[str, float]
    best_val: float
    last: Path
    best: Path | None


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


def validation_poses(model, val_set: ShardWindows, config: TrainConfig, device: torch.device) -> dict | None:
    """The first batch of validation windows through the model (no state carried in): the VIO-se3 and the
    label se3 of their pairs, chained in window order ({'deepvio', 'labels'}: (M + 1, 4, 4) poses of each
    pair's current camera in the first camera's optical frame); None without validation windows."""
    batch = next(iter(DataLoader(val_set, batch_size=config.batch_size, num_workers=0)), None)
    if batch is None:
        return None
    batch, was = to_device(batch, device), model.training
    model.eval()
    with torch.no_grad(), autocast(config, device):
        out = model(batch["frames"], batch["imu"] if config.model.use_imu else None)
    model.train(was)
    relative = {"deepvio": out["vio_se3"], "labels": batch["se3"]}  # [B x T x 6] each
    return {k: chain(np_se3.exp(v.flatten(0, 1).double().cpu().numpy())) for k, v in relative.items()}


class GraphView(torch.nn.Module):
    """DeepVIO's layers as TensorBoard's graph traces them: frames [B x T x 2C x H x W] (and imu
    [B x T x N x 6]) in, vio_se3 [B x T x 6] out. The forward's dict holds lists and, for VO-F, None, which a
    trace cannot return; and the status update (gradient steps on S inside the forward) does not trace, so
    the view runs a copy of the model with the same weights and no status update."""

    def __init__(self, model: DeepVIO) -> None:
        super().__init__()
        self.model = DeepVIO(dataclasses.replace(model.config, status_update=False))
        self.model.load_state_dict(model.state_dict())
        self.model.to(next(model.parameters()).device).train(model.training)

    def forward(self, frames: torch.Tensor, imu: torch.Tensor | None = None) -> torch.Tensor:
        return self.model(frames, imu)["vio_se3"]


def log_graph(run_log: RunLog, model: DeepVIO, batch: dict, config: TrainConfig) -> None:
    """The model's graph into TensorBoard, traced in eval mode on the first window of a batch (small preset
    only: tracing the paper's size costs more than it shows), leaving the model and the RNG as they were."""
    if config.preset != "small":
        return
    inputs = (batch["frames"][:1],) + ((batch["imu"][:1],) if config.model.use_imu else ())
    with torch.random.fork_rng(devices=[]), torch.no_grad():  # the copy's initial weights draw numbers
        run_log.graph(GraphView(model).eval(), inputs)


def train(config: TrainConfig, resume: Path | None = None, until: int | None = None) -> Result:
    """Train as configured (or continue the run in checkpoint `resume`); returns the Result on every rank.

    until: stop (with a checkpoint) once this step is reached, e.g. to split a run over time-limited jobs;
    the learning-rate schedule still follows the configured length. A run that fails before its first
    checkpoint removes what it wrote (config.json, metrics.csv, tb/; its folder if it made it), so that
    no run folder is left that looks like a run and holds none.
    """
    out = Path(config.out)
    before = set(os.listdir(out)) if out.is_dir() else None
    try:
        return _train(config, resume, until)
    except BaseException:
        _remove_failed_start(out, before)
        raise


def _remove_failed_start(out: Path, before: set[str] | None) -> None:
    """Remove what a run wrote into out when it holds no checkpoint (before: out's entries at the start,
    None when there was no out)."""
    if (
        os.environ.get("RANK", "0") != "0"
        or not out.is_dir()
        or any((out / n).is_file() for n in ("last.pt", "best.pt"))
    ):
        return  # under torchrun rank 0 alone writes the run folder
    if before is None:
        shutil.rmtree(out, ignore_errors=True)
        return
    for name in set(os.listdir(out)) - before:
        path = out / name
        if path.is_dir():
            shutil.rmtree(path, ignore_errors=True)
        else:
            path.unlink(missing_ok=True)


def _train(config: TrainConfig, resume: Path | None, until: int | None) -> Result:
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
        log.debug("training statistics: %s", stats.to_dict())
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
    try:
        last_terms: dict[str, float] = {}
        last_val: dict[str, float] = {}
        model.train()
        started, batches, first = time.perf_counter(), iter(loader), step
        stop = total if until is None else min(until, total)
        timed = None  # (step, time) once the first step (loader start-up, warm-up) is over
        while step < stop:
            batch = to_device(next(batches), ctx.device)
            if step == 0 and run_log.enabled:  # once per run: a resumed run has its graph
                log_graph(run_log, core, batch, config)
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
                    if run_log.enabled:
                        run_log.trajectory(step, validation_poses(core, val_set, config, ctx.device))
                if val and val["total"] < best:  # the same on every rank: validation is pooled
                    best = val["total"]
                    save(out / "best.pt", config, core, optimizer, scheduler, scaler, step, best, ctx, streams, **extra)
            if step % ckpt_every == 0 or step in (total, stop):
                save(out / "last.pt", config, core, optimizer, scheduler, scaler, step, best, ctx, streams, **extra)
        final = {f"train_{k}": v for k, v in last_terms.items()} | {f"val_{k}": v for k, v in last_val.items()}
        run_log.finish(step, final | {"best_val_total": best})
    finally:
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


def config_of_checkpoint(path: Path) -> TrainConfig:
    """The training config a checkpoint was written with (for ``--resume`` without ``--config``)."""
    return from_dict(checkpoint.load(path)["train_config"])
