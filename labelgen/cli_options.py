"""What the ``labelgen`` commands share: their option lists, the config overrides those options
stand for, the one-line error handler and the progress bar.

Only :mod:`labelgen.cli` imports this module.
"""

from __future__ import annotations

import functools
import sys
from pathlib import Path

import click

from labelgen.errors import LabelgenError, describe_os_error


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


def _apply(options: list, fn):
    """Decorate fn with the click options, the first one listed first in --help."""
    for option in reversed(options):
        fn = option(fn)
    return fn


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
            type=click.Choice(["kitti", "euroc"]),
            default="kitti",
            show_default=True,
            help="On-disk layout and defaults: 'kitti' = street, car, 1241x376 @ 10 Hz, 100 Hz oxts IMU; "
            "'euroc' = room, hand-held/MAV motion, 752x480 @ 20 Hz, 200 Hz IMU.",
        ),
        click.option("--frames", type=int, default=200, show_default=True, help="Number of stereo frames."),
        click.option(
            "--trajectory",
            default=None,
            help="'car' (KITTI-like, ~1 m/frame), 'handheld' (EuRoC-like, strong rotations), or a KITTI "
            "pose file to follow (e.g. poses/05.txt, read at 10 Hz). Default from --layout.",
        ),
        click.option("--width", type=int, default=None, help="Image width in pixels."),
        click.option("--height", type=int, default=None, help="Image height in pixels."),
        click.option("--fx", type=float, default=None, help="Focal length x, pixels."),
        click.option("--fy", type=float, default=None, help="Focal length y, pixels."),
        click.option("--cx", type=float, default=None, help="Principal point x, pixels."),
        click.option("--cy", type=float, default=None, help="Principal point y, pixels."),
        click.option("--baseline", type=float, default=None, help="Stereo baseline, metres."),
        click.option("--rate", "rate_hz", type=float, default=None, help="Frame rate, Hz."),
        click.option("--imu-rate", "imu_rate_hz", type=float, default=None, help="IMU rate, Hz."),
        click.option("--speed", type=float, default=None, help="Mean speed of the 'car' trajectory, m/s."),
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
        click.option("--image-noise", type=float, default=None, help="Image noise std in grey levels (default 1)."),
        click.option(
            "-j",
            "--workers",
            type=int,
            default=1,
            show_default=True,
            help="Worker processes; the output is identical for any number.",
        ),
        click.option("--force", is_flag=True, help="Render even when OUT already holds a sequence with this config."),
        click.option(
            "--colour/--grey",
            default=False,
            show_default=True,
            help="Also write the colour pair (KITTI image_2/image_3).",
        ),
    ]
    return _apply(options, fn)


def label_options(fn):
    """Options shared by the labelling commands (kitti, euroc, synthetic)."""
    options = [
        click.option("--out", type=click.Path(path_type=Path), required=True, help="Output folder of the shards."),
        click.option("--seq", "selection", default=None, help="Sequences, e.g. '00-08' or '00,02,05-07'; default all."),
        click.option("-j", "--workers", type=int, default=1, show_default=True, help="Worker processes."),
        click.option(
            "--config",
            "config_file",
            type=click.Path(path_type=Path),
            default=None,
            help="YAML or TOML config file; the options below override it.",
        ),
        click.option("--format", "fmt", type=click.Choice(["mcap", "npz"]), default=None, help="Shard format [mcap]."),
        click.option("--shard-size", type=int, default=None, help="Pairs per shard [100]."),
        click.option(
            "--image-codec",
            type=click.Choice(["raw", "png", "jpeg"]),
            default=None,
            help="How images are stored in shards [raw].",
        ),
        click.option("--width", type=int, default=None, help="Training resolution width [640]."),
        click.option("--height", type=int, default=None, help="Training resolution height [192]."),
        click.option("--colour/--grey", default=None, help="Colour or grey images [grey]."),
        click.option("--disparity", default=None, help="Disparity backend: sgbm or psmnet [sgbm]."),
        click.option("--disparity-scale", type=float, default=None, help="SGBM scale: 1.0 full, 0.5 half."),
        click.option("--psmnet-checkpoint", default=None, help="PSMNet weights file (official format)."),
        click.option("--device", default=None, help="Torch device for PSMNet: cpu or cuda [cpu]."),
        click.option("--registration", default=None, help="ICP backend: o3d-point-to-plane, o3d-gicp or kiss-icp."),
        click.option("--guess", default=None, help="Initial guess: identity, constant-velocity, gyro or pnp."),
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
    }


class ProgressBar:
    """A click progress bar on stderr, opened once the run knows how many items it has."""

    def __init__(self, label: str):
        self.label = label
        self._bar = None

    def start(self, total: int) -> None:
        self._bar = click.progressbar(length=total, label=self.label, show_eta=True, show_pos=True, file=sys.stderr)
        self._bar.__enter__()

    def update(self, n: int) -> None:
        self._bar.update(n)

    def __enter__(self) -> ProgressBar:
        return self

    def __exit__(self, *exc) -> None:
        if self._bar is not None:
            self._bar.__exit__(*exc)
