"""A run's state across processes: checkpoints written by rank 0 with every rank's RNG and carried
stream states gathered (trainer.checkpoint holds the file format), and a run restored from one."""

from __future__ import annotations

from pathlib import Path

import torch.distributed as dist

from trainer import checkpoint
from trainer.config import TrainConfig
from trainer.device import Context
from trainer.errors import CheckpointError
from trainer.guard import check_finite_weights
from trainer.models import ModelConfig
from trainer.streams import StreamState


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
    try:
        model.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        scaler.load_state_dict(ckpt["scaler"])
        checkpoint.set_rng_states(ckpt["rng"][ctx.rank])
    except (RuntimeError, ValueError, KeyError, TypeError, IndexError) as exc:
        raise CheckpointError(
            f"{path}: cannot resume, the saved state does not fit this run ({checkpoint.whole_message(exc)})"
        ) from None
    if streams is not None and ckpt.get("streams"):
        streams.states = StreamState.from_dict(ckpt["streams"][ctx.rank]).states
    return int(ckpt["step"]), float(ckpt["best_val"])
