"""The ``trainer`` command line. Training and evaluation commands build on labelgen shards."""

from __future__ import annotations

import functools
import json
import logging
import math
import os
import sys
from pathlib import Path

import click

from labelgen.console import DEVICE_HELP, Progress, VerbosityGroup, pose_format_option
from trainer import __version__


def _friendly(fn):
    """Turn known errors (the trainer's, labelgen's, and the system's: disk full, no permission) into one
    line on stderr and exit code 1."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        from labelgen.errors import LabelgenError, describe_os_error
        from trainer.errors import TrainerError

        try:
            return fn(*args, **kwargs)
        except (TrainerError, LabelgenError) as exc:
            click.echo(f"error: {exc}", err=True)
        except OSError as exc:
            click.echo(f"error: {describe_os_error(exc)}", err=True)
        sys.exit(1)

    return wrapper


@click.group(cls=VerbosityGroup, base_level=logging.INFO)
@click.version_option(__version__, prog_name="trainer")
def main() -> None:
    """DeepVIO training and evaluation (CNN-Flow, LSTM-IMU, FC-Fusion) from label shards.

    Every command takes -v/-q (more or less log output) after its name.
    """


@main.command("metrics")
@click.option("--gt", type=click.Path(path_type=Path), required=True, help="Ground-truth pose file.")
@click.option("--est", type=click.Path(path_type=Path), required=True, help="Estimated pose file.")
@pose_format_option("Both files: KITTI (12 numbers per line, one pose per frame) or TUM (t x y z qx qy qz qw).")
@click.option(
    "--align",
    type=click.Choice(["se3", "sim3", "none"]),
    default="se3",
    show_default=True,
    help="Umeyama alignment of est onto gt before APE and RPE (sim3 also corrects the scale).",
)
@click.option("--rpe-delta", type=float, default=None, help="RPE over this delta only [default: 1 frame and 10 m].")
@click.option("--rpe-unit", type=click.Choice(["frames", "m"]), default="frames", show_default=True)
@click.option("--max-diff", type=float, default=0.01, show_default=True, help="TUM: largest time difference (s).")
@click.option(
    "--evo-2018-pairs",
    "evo_2018",
    is_flag=True,
    help="RPE pairs in metres as evo's 2018 releases picked them (not from pose 0: one pair less).",
)
@click.option(
    "--evo-results",
    type=click.Path(path_type=Path, file_okay=False),
    help="Also write evo's result zips (evo_res reads them) into this folder, one subfolder per metric.",
)
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
@_friendly
def metrics(
    gt: Path, est: Path, fmt: str, align: str, rpe_delta: float | None, rpe_unit: str, max_diff: float, evo_2018: bool,
    evo_results: Path | None, as_json: bool,
) -> None:  # fmt: skip
    """KITTI devkit t_rel / r_rel (with the per-length table), APE and RPE of EST against GT, as evo computes them
    (translation in m, rotation angle in deg).

    The devkit starts segments every 10 poses and takes speeds at 10 Hz: for TUM files at
    other rates its t_rel / r_rel still hold but its speeds do not. RPE pairs in metres
    follow evo 1.38 (path of the aligned estimate, consecutive pairs from pose 0).
    """
    from labelgen.eval import kitti_devkit as m
    from labelgen.eval.trajectory_io import read_trajectory

    deltas = m.DEFAULT_RPE if rpe_delta is None else ((rpe_delta, rpe_unit),)
    gt_traj, est_traj = read_trajectory(gt, fmt), read_trajectory(est, fmt)
    result = m.evaluate(
        gt_traj, est_traj, align=align, rpe_deltas=deltas, max_diff_s=max_diff, evo_2018=evo_2018,
        results_folder=evo_results,
    )  # fmt: skip
    click.echo(json.dumps(result, indent=2) if as_json else m.format_evaluation(result))


def _setting(text: str) -> tuple[str, object]:
    """'model.use_imu=false' -> ('model.use_imu', False): the value is read as YAML."""
    import yaml

    key, sep, value = text.partition("=")
    if not sep or not key:
        raise click.BadParameter(f"expected KEY=VALUE (e.g. model.use_imu=false), found {text!r}", param_hint="--set")
    try:
        return key.strip(), yaml.safe_load(value)
    except yaml.YAMLError as exc:
        reason = " ".join(str(exc).split())
        raise click.BadParameter(f"{text!r}: the value is not valid YAML ({reason})", param_hint="--set") from None


@main.command("train")
@click.option(
    "--config",
    "config_file",
    type=click.Path(path_type=Path),
    help="YAML or TOML training config, or a shipped config by name: demo, synth-long (trainer/configs/).",
)
@click.option("--labels", multiple=True, show_default="labels/kitti", help="Label folder or shard (repeatable).")
@click.option("--seq", show_default="00-02,04-08", help="Sequence selection, e.g. 00-02,04-08 ('' for all).")
@click.option("--out", show_default="runs/train", help="Output folder for checkpoints and logs.")
@click.option("--epochs", type=int, show_default="200", help="Passes over the training windows.")
@click.option("--steps", type=int, help="Optimiser steps instead of epochs.")
@click.option("--batch-size", type=int, show_default="32", help="Windows per step and process.")
@click.option("--device", show_default="auto", help=DEVICE_HELP)
@click.option(
    "--precision",
    type=click.Choice(["auto", "fp32", "bf16", "fp16"]),
    show_default="auto: bf16 on a CUDA device that supports it, else fp32",
    help="Autocast precision.",
)
@click.option(
    "-j",
    "--workers",
    type=click.IntRange(min=0),
    show_default="2 on a CPU, the cores less one on CUDA (at most 16)",
    help="Loader worker processes per process.",
)
@click.option("--set", "settings", multiple=True, help="Any setting as KEY=VALUE, e.g. model.use_imu=false.")
@click.option("--resume", type=click.Path(path_type=Path), help="Continue the run of this checkpoint exactly.")
@click.option("--until", type=int, help="Stop (with a checkpoint) at this step; resume later.")
@_friendly
def train_command(config_file, labels, seq, out, epochs, steps, batch_size, device, precision, workers, settings,
                  resume, until) -> None:  # fmt: skip
    """Train DeepVIO on label shards (defaults: the paper's KITTI set-up: Adam, batch 32, 640x192, 200 epochs).

    With --resume and no --config the run's own config (from the checkpoint) is used. Under
    torchrun each process trains on its share of the shards (DistributedDataParallel).
    Example: trainer train --config demo --set data.flip=0.5
    """
    from trainer.config import load_train_config, overridden
    from trainer.train import config_of_checkpoint, train

    overrides = dict(_setting(s) for s in settings)
    named = {"sequences": seq, "out": out, "epochs": epochs, "steps": steps, "batch_size": batch_size,
             "device": device, "precision": precision, "data.workers": workers}  # fmt: skip
    overrides.update({k: v for k, v in named.items() if v is not None})
    if labels:
        overrides["labels"] = list(labels)
    if resume is not None and config_file is None:
        cfg = overridden(config_of_checkpoint(resume), overrides)
    else:
        cfg = load_train_config(config_file, overrides)
    try:
        result = train(cfg, resume=resume, until=until)
    except BaseException:
        _leave_process_group(wait=False)  # the other ranks may never reach a barrier
        raise
    _leave_process_group()
    if not math.isfinite(result.best_val):
        best = f", no validation windows (best {result.best} is the last checkpoint)" if result.best else ""
    else:
        best = f", best validation loss {result.best_val:.4g} in {result.best}"
    if os.environ.get("RANK", "0") == "0":  # under torchrun, say it once
        click.echo(f"trained {result.steps} steps: last checkpoint {result.last}{best}")


def _leave_process_group(wait: bool = True) -> None:
    """Under torchrun: wait for every rank, then shut the process group down before the interpreter exits
    (left to exit, gloo's threads can abort a rank with 'terminate called without an active exception')."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        if wait:
            dist.barrier()
        dist.destroy_process_group()


def _checkpoint(text: str) -> tuple[str, Path]:
    """'VIO-U=runs/u/best.pt' -> ('VIO-U', path); a bare path is named after its run folder."""
    name, sep, path = text.rpartition("=")
    path = Path(path if sep else text)
    return (name if sep else path.parent.name or "model"), path


@main.command("eval")
@click.option("--ckpt", "ckpts", multiple=True, required=True, help="[NAME=]checkpoint (repeatable, e.g. VO-F=...).")
@click.option("--labels", multiple=True, required=True, help="Label folder or shard (repeatable).")
@click.option("--seq", required=True, help="Sequences to evaluate, e.g. 09,10.")
@click.option("--out", type=click.Path(path_type=Path), required=True, help="Output folder.")
@click.option(
    "--perturb", default="", help="Perturb the data, e.g. imu-drop=0.9,miscalib=10 (also imu-offset, cam-drop)."
)
@click.option("--robustness", is_flag=True, help="Also run the paper's Table IV tests and print their table.")
@click.option("--device", default="auto", show_default=True, help=DEVICE_HELP)
@click.option(
    "--reset-every",
    type=click.IntRange(min=0),
    default=0,
    show_default=True,
    help="Restart the LSTM and bias state every N pairs (0: never, online odometry over the whole sequence).",
)
@click.option(
    "--truth",
    "truth",
    multiple=True,
    type=click.Path(path_type=Path, exists=True, file_okay=False),
    help="Synthetic data root (or sequence folder) whose truth/ holds the true IMU biases: S is compared with them.",
)
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the perturbations.")
@click.option(
    "-j",
    "--workers",
    type=click.IntRange(min=1),
    default=1,
    show_default=True,
    help="Sequences of a checkpoint (and the robustness tests' passes over them) evaluated at once, each in a "
    "process of its own; the same figures as -j 1, but latency is measured beside the others.",
)
@click.option(
    "--expect-better", default="", help="Fail unless the model's t_rel beats these, e.g. lstm-imu,gyro-const-speed."
)
@_friendly
def eval_command(ckpts, labels, seq, out, perturb, robustness, device, reset_every, truth, seed, workers,
                 expect_better) -> None:  # fmt: skip
    """Run trained models over whole sequences; write poses (KITTI, TUM), the Table-I metrics table with
    the baselines (trainer.evaluate), trajectory and error plots.

    Example: trainer eval --ckpt runs/train/best.pt --labels labels/kitti --seq 09,10 --out runs/eval
    """
    from labelgen.core.selection import parse_selection
    from trainer.device import resolve_device
    from trainer.evaluate import run_evaluation

    device = str(resolve_device(device))

    checkpoints = dict(_checkpoint(c) for c in ckpts)
    try:
        with Progress("evaluating pairs") as progress:
            summary = run_evaluation(
                checkpoints, labels, parse_selection(seq), out, perturb=perturb, robustness=robustness,
                device=device, reset_every=reset_every, seed=seed, progress=progress, truth=truth, workers=workers,
            )  # fmt: skip
    except ValueError as exc:  # a malformed --perturb
        raise click.ClickException(str(exc)) from None
    click.echo(summary.table_md)
    for name, lat in summary.latency.items():
        click.echo(f"{name}: {lat['median_ms']:.2f} ms per frame (median of {lat['calls']} calls, batch 1, {device})")
    for name, sequences in summary.bias.items():
        for sequence, tracked in sequences.items():
            for at, check in tracked["checks"].items():
                click.echo(
                    f"{name} {sequence}: gyro bias from S after {at}: error {check['gyro_error']:.5f} rad/s "
                    f"({100 * check['gyro_relative']:.0f} % of the true bias)"
                )
    click.echo(f"metrics, poses and plots in {out} (table.md, metrics.json, */*_trajectory.png, */*_errors.png)")
    if expect_better:
        try:
            rows = summary.checks([b.strip() for b in expect_better.split(",") if b.strip()])
        except ValueError as exc:
            raise click.ClickException(str(exc)) from None
        for model, baseline, ours, theirs, better in rows:
            verdict = "passed" if better else "FAILED"
            click.echo(f"check {model} t_rel {ours:.2f} % < {baseline} {theirs:.2f} %: {verdict}")
        if not all(row[-1] for row in rows):
            raise click.ClickException("the model does not beat every expected baseline")


if __name__ == "__main__":
    main()
