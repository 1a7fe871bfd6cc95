"""The ``labelgen`` command line: parses, builds config, calls the library, reports.

Known errors (LabelgenError) end in one line on stderr and exit code 1.
"""

from __future__ import annotations

import functools
import logging
import sys
from pathlib import Path

import click

from labelgen import __version__
from labelgen.errors import LabelgenError


def _friendly(fn):
    """Turn package errors into one clear line and exit code 1."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except LabelgenError as exc:
            click.echo(f"error: {exc}", err=True)
            sys.exit(1)

    return wrapper


@click.group()
@click.version_option(__version__, prog_name="labelgen")
@click.option("-v", "--verbose", count=True, help="More log output (-v info, -vv debug).")
def main(verbose: int) -> None:
    """DeepVIO label generation: stereo + IMU recordings -> supervision labels."""
    level = logging.WARNING - 10 * min(verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")


@main.command()
@click.option(
    "--out",
    type=click.Path(path_type=Path),
    required=True,
    help="Output folder of the sequence (e.g. datasets/synthetic/kitti_like).",
)
@click.option(
    "--layout",
    type=click.Choice(["kitti", "euroc"]),
    default="kitti",
    show_default=True,
    help="On-disk layout and defaults: 'kitti' = street, car, 1241x376 @ 10 Hz, 100 Hz oxts IMU; "
    "'euroc' = room, hand-held/MAV motion, 752x480 @ 20 Hz, 200 Hz IMU.",
)
@click.option("--frames", type=int, default=200, show_default=True, help="Number of stereo frames.")
@click.option(
    "--trajectory",
    default=None,
    help="'car' (KITTI-like, ~1 m/frame), 'handheld' (EuRoC-like, strong rotations), or a KITTI "
    "pose file to follow (e.g. poses/05.txt, read at 10 Hz). Default from --layout.",
)
@click.option("--width", type=int, default=None, help="Image width in pixels.")
@click.option("--height", type=int, default=None, help="Image height in pixels.")
@click.option("--fx", type=float, default=None, help="Focal length x, pixels.")
@click.option("--fy", type=float, default=None, help="Focal length y, pixels.")
@click.option("--cx", type=float, default=None, help="Principal point x, pixels.")
@click.option("--cy", type=float, default=None, help="Principal point y, pixels.")
@click.option("--baseline", type=float, default=None, help="Stereo baseline, metres.")
@click.option("--rate", "rate_hz", type=float, default=None, help="Frame rate, Hz.")
@click.option("--imu-rate", "imu_rate_hz", type=float, default=None, help="IMU rate, Hz.")
@click.option("--speed", type=float, default=None, help="Mean speed of the 'car' trajectory, m/s.")
@click.option("--moving", type=int, default=None, help="Number of independently moving objects.")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed; equal seeds give equal output.")
@click.option(
    "--imu-noise/--no-imu-noise",
    default=True,
    show_default=True,
    help="White noise and bias random walk (EuRoC imu0 densities) or a perfect IMU.",
)
@click.option("--image-noise", type=float, default=None, help="Image noise std in grey levels (default 1).")
@click.option(
    "-j",
    "--workers",
    type=int,
    default=1,
    show_default=True,
    help="Worker processes; the output is identical for any number.",
)
@click.option(
    "--colour/--grey", default=False, show_default=True, help="Also write the colour pair (KITTI image_2/image_3)."
)
@_friendly
def synth(out: Path, layout: str, frames: int, workers: int, **options) -> None:
    """Render a synthetic stereo + IMU sequence with exact ground truth.

    Writes the real KITTI (sequences/00, poses/00.txt, raw/ oxts) or EuRoC
    (mav0/) layout, so `labelgen kitti`/`labelgen euroc` and the readers take
    it unchanged, plus truth/ (per frame: depth, disparity, flow to the next
    frame, dynamic mask, object ids; IMU states with true biases) and
    meta.json. Example: labelgen synth --out datasets/synthetic/kitti_like
    """
    from labelgen.synth.sequence import SynthConfig, render_sequence

    cfg = SynthConfig.preset(layout, frames=frames, **options)
    cfg.validate()
    with click.progressbar(
        length=cfg.frames, label="rendering frames", show_pos=True, show_eta=True, file=sys.stderr
    ) as bar:
        summary = render_sequence(cfg, out, workers=workers, progress=bar.update)
    click.echo(format_synth_summary(summary, out))


def format_synth_summary(s: dict, out: Path) -> str:
    c = s["config"]
    kinds: dict[str, int] = {}
    for kind in s["objects"].values():
        kinds[kind] = kinds.get(kind, 0) + 1
    rows = [
        ("folder", str(out)),
        ("layout", f"{s['layout']} ({c['trajectory']} trajectory)"),
        ("frames", f"{s['frames']} at {c['width']}x{c['height']}, {c['rate_hz']:g} Hz"),
        ("path", f"{s['path_length_m']:.1f} m, {s['mean_speed_m_per_frame']:.2f} m/frame"),
        ("max rotation rate", f"{s['max_rotation_rate_deg_s']:.1f} deg/s"),
        ("stereo", f"f = {c['fx']:.1f} px, baseline = {c['baseline']:.4f} m"),
        ("IMU", f"{s['imu_samples']} samples at {c['imu_rate_hz']:g} Hz, noise {'on' if c['imu_noise'] else 'off'}"),
        ("scene", f"{s['triangles']} triangles; " + ", ".join(f"{n} {k}" for k, n in sorted(kinds.items()))),
        ("moving objects", f"{s['moving_objects']} ({100 * s['dynamic_pixel_fraction']:.1f} % of pixels)"),
        ("sky", f"{100 * s['sky_pixel_fraction']:.1f} % of pixels"),
        ("time", f"{s['seconds']:.1f} s ({s['seconds'] / s['frames']:.2f} s/frame)"),
    ]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


@main.command()
@click.argument("dataset", type=click.Choice(["kitti", "euroc", "synthetic"]))
@click.option("--root", type=click.Path(path_type=Path), required=True, help="Dataset root folder.")
@click.option("--seq", "selection", default=None, help="Sequences, e.g. '00-08' or '00,02,05-07'; default all.")
@click.option("--raw-root", type=click.Path(path_type=Path), default=None, help="KITTI raw folder (IMU).")
@click.option(
    "--imu-mat-dir",
    type=click.Path(path_type=Path),
    default=None,
    help="KITTI: folder of pre-resampled XX.mat IMU files (instead of raw oxts).",
)
@_friendly
def info(dataset: str, root: Path, selection: str | None, raw_root: Path | None, imu_mat_dir: Path | None) -> None:
    """Summarise dataset sequences as the readers see them (frames, calibration, IMU, ground truth)."""
    from labelgen.readers import open_sequence, parse_selection, reader_class

    names = parse_selection(selection) if selection else reader_class(dataset).sequences(root)
    options = {"raw_root": raw_root, "imu_mat_dir": imu_mat_dir} if dataset == "kitti" else {}
    for name in names:
        reader = open_sequence(dataset, root, name, **options)
        first = reader[0]
        duration = (reader.times_ns[-1] - reader.times_ns[0]) / 1e9
        gt = "yes" if first.T_world_cam is not None else "none"
        click.echo(
            f"{dataset} {reader.sequence}: {len(reader)} frames, {duration:.1f} s, "
            f"{reader.image_size[0]}x{reader.image_size[1]}, f = {reader.K[0, 0]:.2f} px, "
            f"baseline = {reader.baseline:.4f} m, ground truth: {gt}"
        )
        click.echo(f"  IMU: {reader.imu_status}")
