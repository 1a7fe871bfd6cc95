"""What the ``labelgen`` commands share: their option lists, the config overrides those options
stand for, the one-line error handler and the data roots (progress and -v/-q: labelgen.console).

Only :mod:`labelgen.cli` imports this module.
"""

from __future__ import annotations

import functools
import math
import os
import sys
from pathlib import Path

import click

from labelgen.console import DEVICE_HELP
from labelgen.errors import DatasetError, LabelgenError, describe_os_error


def friendly(fn):
    """Turn package errors (and the system's OSErrors) into one clear line and exit code 1."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except LabelgenError as exc:
            click.echo(f"error: {exc}", err=True)
            sys.exit(1)
        except OSError as exc:  # the system's: a full disk, no permission
            click.echo(f"error: {describe_os_error(exc)}", err=True)
            sys.exit(1)

    return wrapper


def available_cores() -> int:
    """The CPU cores this process may run on (its affinity mask, e.g. a cluster job's share), at least 1."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return os.cpu_count() or 1


# Where datasets/README.md puts each dataset (relative to the checkout, where the commands are typed),
# what goes there, and the README section that shows its layout.
DATA_ROOTS = {
    "kitti": (Path("datasets/kitti"), "the KITTI odometry data (sequences/, poses/)", "KITTI odometry"),
    "kitti-raw": (
        Path("datasets/kitti_raw"),
        "the KITTI raw drives (<date>/<date>_drive_NNNN_sync/)",
        "KITTI raw drives as a dataset",
    ),
    "euroc": (Path("datasets/euroc"), "the EuRoC MAV sequences (<name>/mav0/)", "EuRoC MAV"),
    "synthetic": (
        Path("datasets/synthetic"),
        "the outputs of `labelgen synth --out datasets/synthetic/NAME`",
        "Synthetic",
    ),
}


def dataset_root(dataset: str, root: Path | None) -> Path:
    """The data root of a command (root, or the one datasets/README.md documents); a missing folder is one
    line saying where the data goes."""
    default, what, section = DATA_ROOTS[dataset]
    root = default if root is None else root
    if not root.is_dir():
        raise DatasetError(f'no such folder: put {what} there as datasets/README.md shows under "{section}"', root)
    return root


def _apply(options: list, fn):
    """Decorate fn with the click options, the first one listed first in --help."""
    for option in reversed(options):
        fn = option(fn)
    return fn


def workers_option(more: str = ""):
    """-j/--workers of labelgen, defaulting to the cores this process may use."""
    return click.option(
        "-j",
        "--workers",
        type=click.IntRange(min=1),
        default=available_cores(),
        show_default=True,
        help="Worker processes (default: the cores this process may use)" + (f"; {more}." if more else "."),
    )


def synth_options(fn):
    """Options of ``labelgen synth``."""
    options = [
        click.option(
            "--out",
            type=click.Path(path_type=Path),
            required=True,
            help="Output folder of the sequence (e.g. datasets/synthetic/kitti_like).",
        ),
        click.option(
            "--layout",
            type=click.Choice(["kitti", "kitti-raw", "euroc"]),
            default="kitti",
            show_default=True,
            help="On-disk layout and defaults: 'kitti' = street, car, 1241x376 @ 10 Hz, 100 Hz oxts IMU; "
            "'kitti-raw' = the same street as a KITTI raw drive (_sync with 10 Hz oxts, _extract with 100 Hz), "
            "1242x375 @ 9.7 Hz; 'euroc' = room, hand-held/MAV motion, 752x480 @ 20 Hz, 200 Hz IMU.",
        ),
        click.option(
            "--scene",
            type=click.Choice(["street", "highway"]),
            default=None,
            help="KITTI layout: 'street' (town, 10 m/s; default) or 'highway' (open road, guard rails, sparse far "
            "structure, few near features, 25 m/s).",
        ),
        click.option("--frames", type=int, default=200, show_default=True, help="Number of stereo frames."),
        click.option(
            "--trajectory",
            default=None,
            help="'car' (KITTI-like, ~1 m/frame), 'handheld' (EuRoC-like, strong rotations), or a KITTI "
            "pose file to follow (e.g. poses/05.txt, read at 10 Hz). Default from --layout.",
        ),
        click.option(
            "--width",
            type=int,
            default=None,
            help="Image width in pixels; with --height, and without --fx/--fy/--cx/--cy, the layout's camera "
            "scaled to the size (the same view).",
        ),
        click.option("--height", type=int, default=None, help="Image height in pixels (see --width)."),
        click.option("--fx", type=float, default=None, help="Focal length x, pixels."),
        click.option("--fy", type=float, default=None, help="Focal length y, pixels."),
        click.option("--cx", type=float, default=None, help="Principal point x, pixels."),
        click.option("--cy", type=float, default=None, help="Principal point y, pixels."),
        click.option("--baseline", type=float, default=None, help="Stereo baseline, metres."),
        click.option("--rate", "rate_hz", type=float, default=None, help="Frame rate, Hz."),
        click.option("--imu-rate", "imu_rate_hz", type=float, default=None, help="IMU rate, Hz."),
        click.option(
            "--speed",
            metavar="V|random:LO-HI",
            callback=_speed,
            default=None,
            help="Speed of the 'car' trajectory, m/s (the mean for 'cruise', the peak for 'stop-and-go', the last "
            "for 'ramp'), or random:LO-HI, e.g. random:4-16, for one speed per sequence drawn uniformly from LO-HI "
            "with its seed. Default 10 (highway 25).",
        ),
        click.option(
            "--speed-profile",
            type=click.Choice(["cruise", "stop-and-go", "ramp", "varied"]),
            default=None,
            help="How the 'car' drives: 'cruise' (default: about --speed, +-20 % smooth changes); 'stop-and-go' "
            "(cruises at 70-100 % of --speed, brakes (peak 2.5-4.5 m/s^2) to a full stop held 1-3 s, pulls away "
            "(peak 2-3.5 m/s^2), over and over: the first stop after 1-3 s, the next after every 2-6 s of "
            "cruising); 'ramp' (stands 1 s, then speeds up steadily to --speed just after the last frame); "
            "'varied' (every 1-4 s a new level, uniform in 10-100 % of --speed or a stop one time in four, reached "
            "at 1.5-3.5 m/s^2: one drive over the whole range of speeds).",
        ),
        click.option("--moving", type=int, default=None, help="Number of independently moving objects."),
        click.option(
            "--movers",
            type=click.Choice(["default", "hard"]),
            default=None,
            help="'hard' adds movers that challenge the dynamic mask: a truck beside and ahead filling about a "
            "quarter of the image, a car crossing in front that stops and goes, a car ahead that drops back "
            "towards the camera (room: a large box crossing close in front, a box coming towards the camera).",
        ),
        click.option("--seed", type=int, default=0, show_default=True, help="Seed; equal seeds give equal output."),
        click.option(
            "--imu-noise/--no-imu-noise",
            default=True,
            show_default=True,
            help="White noise and bias random walk (EuRoC imu0 densities) or a perfect IMU.",
        ),
        click.option(
            "--gyro-bias",
            metavar="X,Y,Z|random:MAX",
            callback=_bias,
            default=None,
            help="The gyro's initial bias X,Y,Z in rad/s (IMU frame; default 0.002,-0.001,0.0015), or random:MAX, "
            "e.g. random:0.004: a bias of uniformly random direction and magnitude uniform in [0, MAX] drawn per "
            "sequence from its seed.",
        ),
        click.option(
            "--accel-bias",
            metavar="X,Y,Z|random:MAX",
            callback=_bias,
            default=None,
            help="The accelerometer's initial bias X,Y,Z in m/s^2 (default 0.05,-0.03,0.04), or random:MAX as "
            "--gyro-bias, e.g. random:0.1.",
        ),
        click.option(
            "--extrinsic-jitter",
            metavar="DEG,M",
            callback=_jitter,
            default=None,
            help="DEG,M, e.g. 2,0.05: turn the IMU by an angle uniform in [0, DEG] about a random axis and move it "
            "by a random vector of length uniform in [0, M], drawn per sequence from its seed; every layout's "
            "calibration files and the synthesized IMU use that T_cam_imu. Default 0,0 (the layout's rig).",
        ),
        click.option("--image-noise", type=float, default=None, help="Image noise std in grey levels (default 1)."),
        workers_option("the output is identical for any number"),
        click.option("--force", is_flag=True, help="Render even when OUT already holds a sequence with this config."),
        click.option(
            "--colour/--grey",
            default=False,
            show_default=True,
            help="Also write the colour pair (KITTI image_2/image_3).",
        ),
    ]
    return _apply(options, fn)


def _numbers(text: str, count: int | None, param) -> tuple[float, ...]:
    """'a,b,...' -> floats (count of them, when given), or click's one-line usage error naming the option."""
    try:
        values = tuple(float(x) for x in text.split(","))
    except ValueError:
        values = ()
    if not values or (count is not None and len(values) != count) or not all(map(math.isfinite, values)):
        raise click.BadParameter(f"expected {count or 'some'} comma-separated numbers, found '{text}'", param=param)
    return values


def _speed(ctx, param, text: str | None) -> dict | None:
    """--speed V or random:LO-HI -> the SynthConfig overrides {speed} or {speed_range}."""
    if text is None:
        return None
    if not text.startswith("random:"):
        return {"speed": _numbers(text, 1, param)[0]}
    lo, sep, hi = text[len("random:") :].partition("-")
    if not sep:
        raise click.BadParameter(f"expected random:LO-HI, e.g. random:4-16, found '{text}'", param=param)
    return {"speed_range": (_numbers(lo, 1, param)[0], _numbers(hi, 1, param)[0])}


def _bias(ctx, param, text: str | None) -> dict | None:
    """--gyro-bias/--accel-bias X,Y,Z or random:MAX -> the SynthConfig overrides {gyro_bias} or {gyro_bias_max}."""
    if text is None:
        return None
    name = param.name  # gyro_bias or accel_bias
    if text.startswith("random:"):
        return {f"{name}_max": _numbers(text[len("random:") :], 1, param)[0]}
    return {name: _numbers(text, 3, param)}


def _jitter(ctx, param, text: str | None) -> dict | None:
    """--extrinsic-jitter DEG,M -> the SynthConfig override {extrinsic_jitter}."""
    return None if text is None else {"extrinsic_jitter": _numbers(text, 2, param)}


def synth_overrides(options: dict) -> dict:
    """The SynthConfig overrides of the synth options (those that parse into several fields expanded)."""
    overrides = {}
    for key, value in options.items():
        if isinstance(value, dict):
            overrides.update(value)
        else:
            overrides[key] = value
    return overrides


# The names the labelling options accept and the config defaults they show, kept here so that --help
# needs neither open3d nor OpenCV; tests/labelgen/test_cli_options.py holds them to the registries and RunConfig.
DISPARITY_NAMES = ("sgbm", "psmnet")
REGISTRATION_NAMES = ("o3d-point-to-plane", "o3d-gicp", "kiss-icp")
GUESS_NAMES = ("identity", "constant-velocity", "gyro", "pnp")
ICP_NAMES = ("fallback", "always")
LABEL_DEFAULTS = {
    "fmt": "mcap", "shard_size": "100", "image_codec": "raw", "width": "640", "height": "192", "colour": "grey",
    "disparity": "sgbm", "disparity_scale": "0.5", "device": "auto", "registration": "o3d-gicp", "guess": "pnp",
    "icp": "fallback",
}  # fmt: skip


def label_options(fn=None, *, seq_example: str = "'00-08' or '00,02,05-07'", selection=("--seq",), what="Sequences"):
    """Options shared by the labelling commands (kitti, kitti-raw, euroc, synthetic).

    Used bare (``@label_options``) or with the help example of the sequence choice, and for
    kitti-raw its flags and name (``@label_options(selection=("--drive", "--seq"), what="Drives", ...)``).
    """
    if fn is None:
        return functools.partial(label_options, seq_example=seq_example, selection=selection, what=what)
    shown = LABEL_DEFAULTS  # (keeps the option lines short)
    options = [
        click.option(
            "--out",
            type=click.Path(path_type=Path),
            default=None,
            show_default="labels/<command>",
            help="Output folder of the shards (what trainer train --labels reads).",
        ),
        click.option(*selection, "selection", default=None, help=f"{what}, e.g. {seq_example}; default all."),
        workers_option(),
        click.option(
            "--config",
            "config_file",
            type=click.Path(path_type=Path),
            default=None,
            help="YAML or TOML config file; the options below override it.",
        ),
        click.option(
            "--format", "fmt", type=click.Choice(["mcap", "npz"]), show_default=shown["fmt"], help="Shard format."
        ),
        click.option("--shard-size", type=int, show_default=shown["shard_size"], help="Pairs per shard."),
        click.option(
            "--image-codec",
            type=click.Choice(["raw", "png", "jpeg"]),
            show_default=shown["image_codec"],
            help="How images are stored in shards.",
        ),
        click.option("--width", type=int, show_default=shown["width"], help="Training resolution width."),
        click.option("--height", type=int, show_default=shown["height"], help="Training resolution height."),
        click.option("--colour/--grey", default=None, show_default=shown["colour"], help="Colour or grey images."),
        click.option(
            "--disparity", type=click.Choice(DISPARITY_NAMES), show_default=shown["disparity"], help="Stereo matcher."
        ),
        click.option(
            "--disparity-scale",
            type=float,
            show_default=shown["disparity_scale"],
            help="SGBM scale: 1.0 full, 0.5 half resolution.",
        ),
        click.option("--psmnet-checkpoint", default=None, help="PSMNet weights file (official format)."),
        click.option("--device", show_default=shown["device"], help=f"{DEVICE_HELP} For PSMNet."),
        click.option(
            "--registration", type=click.Choice(REGISTRATION_NAMES), show_default=shown["registration"], help="ICP."
        ),
        click.option(
            "--guess", type=click.Choice(GUESS_NAMES), show_default=shown["guess"], help="Initial guess of the ICP."
        ),
        click.option(
            "--icp",
            type=click.Choice(ICP_NAMES),
            show_default=shown["icp"],
            help="'fallback': a PnP solution is the label, ICP runs only where PnP has none; "
            "'always': ICP refines every guess (paper Sec. III-A).",
        ),
        click.option(
            "--ray",
            "ray_address",
            default=None,
            metavar="auto|HOST:PORT",
            help="Label on a running Ray cluster instead of local workers: 'auto' (the cluster of this machine) "
            "or its head's address; one task per CPU of the cluster (-j does not apply). Every node must see "
            "--root (and --raw-root) at the same path; only this process writes --out. Needs pip install "
            "'deepvio[ray]'.",
        ),
    ]
    return _apply(options, fn)


def label_overrides(options: dict) -> dict:
    """The labelling options as dotted config overrides (None: not given)."""
    return {
        "format": options["fmt"],
        "image_codec": options["image_codec"],
        "shard_size": options["shard_size"],
        "colour": options["colour"],
        "labels.flow.width": options["width"],
        "labels.flow.height": options["height"],
        "labels.disparity.backend": options["disparity"],
        "labels.disparity.scale": options["disparity_scale"],
        "labels.disparity.checkpoint": options["psmnet_checkpoint"],
        "labels.disparity.device": options["device"],
        "labels.registration.backend": options["registration"],
        "labels.registration.guess": options["guess"],
        "labels.registration.icp": options["icp"],
    }
