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
from labelgen.errors import LabelgenError, describe_os_error


def _friendly(fn):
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
@click.option("--force", is_flag=True, help="Render even when OUT already holds a sequence with this config.")
@click.option(
    "--colour/--grey", default=False, show_default=True, help="Also write the colour pair (KITTI image_2/image_3)."
)
@_friendly
def synth(out: Path, layout: str, frames: int, workers: int, force: bool, **options) -> None:
    """Render a synthetic stereo + IMU sequence with exact ground truth.

    Writes the real KITTI (sequences/00, poses/00.txt, raw/ oxts) or EuRoC
    (mav0/) layout, so `labelgen kitti`/`labelgen euroc` and the readers take
    it unchanged, plus truth/ (per frame: depth, disparity, flow to the next
    frame, dynamic mask, object ids; IMU states with true biases) and
    meta.json. Example: labelgen synth --out datasets/synthetic/kitti_like
    """
    from labelgen.synth.config import SynthConfig
    from labelgen.synth.sequence import already_rendered, format_summary, render_sequence

    cfg = SynthConfig.preset(layout, frames=frames, **options)
    cfg.validate()
    if not force and already_rendered(out, cfg):
        click.echo(f"{out} already holds this sequence (same config); nothing to do (--force renders it again)")
        return
    with click.progressbar(
        length=cfg.frames, label="rendering frames", show_pos=True, show_eta=True, file=sys.stderr
    ) as bar:
        summary = render_sequence(cfg, out, workers=workers, progress=bar.update)
    click.echo(format_summary(summary, out))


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
    from labelgen.core.selection import parse_selection
    from labelgen.readers import open_sequence, reader_class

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


# --- labelling ---------------------------------------------------------------------------------------


def _label_options(fn):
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
    for option in reversed(options):
        fn = option(fn)
    return fn


def _overrides(options: dict) -> dict:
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


def _label(dataset: str, root: Path, reader_options: dict, options: dict) -> None:
    from labelgen.config import load_config
    from labelgen.core.selection import parse_selection
    from labelgen.look import format_table
    from labelgen.run import RunProgress, label_dataset

    cfg = load_config(options["config_file"], _overrides(options))
    if options["workers"] < 1:
        raise click.BadParameter("must be at least 1", param_hint="--workers")
    selection = options["selection"]
    with _ProgressBar("labelling pairs") as bar:
        summary = label_dataset(
            dataset,
            root,
            options["out"],
            sequences=parse_selection(selection) if selection else None,
            reader_options=reader_options,
            config=cfg,
            workers=options["workers"],
            progress=RunProgress(on_start=bar.start, on_pairs=bar.update),
        )
    if summary.skipped:
        click.echo(f"skipped {len(summary.skipped)} finished shard(s) with the same config")
    click.echo(format_table(summary.rows))
    for sequence, status in summary.imu_status.items():
        click.echo(f"{sequence} IMU: {status}")
    click.echo(f"shards and manifest in {summary.out}")


class _ProgressBar:
    """A click progress bar on stderr, opened once the run knows how many items it has."""

    def __init__(self, label: str):
        self.label = label
        self._bar = None

    def start(self, total: int) -> None:
        self._bar = click.progressbar(length=total, label=self.label, show_eta=True, show_pos=True, file=sys.stderr)
        self._bar.__enter__()

    def update(self, n: int) -> None:
        self._bar.update(n)

    def __enter__(self) -> _ProgressBar:
        return self

    def __exit__(self, *exc) -> None:
        if self._bar is not None:
            self._bar.__exit__(*exc)


@main.command()
@click.option("--root", type=click.Path(path_type=Path), required=True, help="KITTI odometry folder (sequences/).")
@click.option("--raw-root", type=click.Path(path_type=Path), default=None, help="KITTI raw folder for the IMU.")
@click.option("--imu-mat-dir", type=click.Path(path_type=Path), default=None, help="Folder of pre-resampled XX.mat.")
@_label_options
@_friendly
def kitti(root: Path, raw_root: Path | None, imu_mat_dir: Path | None, **options) -> None:
    """Label KITTI odometry sequences (IMU from KITTI raw when --raw-root is given)."""
    _label("kitti", root, {"raw_root": raw_root, "imu_mat_dir": imu_mat_dir}, options)


@main.command()
@click.option("--root", type=click.Path(path_type=Path), required=True, help="Folder of EuRoC sequences (mav0/).")
@_label_options
@_friendly
def euroc(root: Path, **options) -> None:
    """Label EuRoC MAV sequences (ASL layout)."""
    _label("euroc", root, {}, options)


@main.command("synthetic")
@click.option("--root", type=click.Path(path_type=Path), required=True, help="Folder of `labelgen synth` outputs.")
@_label_options
@_friendly
def synthetic_cmd(root: Path, **options) -> None:
    """Label synthetic sequences; the summary adds flow EPE against the exact ground truth."""
    _label("synthetic", root, {}, options)


# --- looking at labels -------------------------------------------------------------------------------


@main.command()
@click.argument("path", type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
@click.option("--png", "png_dir", type=click.Path(path_type=Path), default=None, help="Write pair pictures here.")
@click.option("--pairs", default="0", show_default=True, help="Record numbers for --png, e.g. '0,10,100'.")
@click.option(
    "--plot",
    "plot_path",
    type=click.Path(path_type=Path),
    default=None,
    help="Draw the chained label trajectory against ground truth into this PNG.",
)
@click.option("--seq", "sequence", default=None, help="Sequence for --plot/--png when the folder has several.")
@_friendly
def inspect(
    path: Path, as_json: bool, png_dir: Path | None, pairs: str, plot_path: Path | None, sequence: str | None
) -> None:
    """Summarise a shard or an output folder; optionally write pictures and a trajectory plot."""
    import json

    from labelgen import look

    summary = look.summarise(path)
    click.echo(json.dumps(summary, indent=2) if as_json else look.format_summary(summary))
    if png_dir is not None:
        records = look.sequence_records(path, sequence)
        folder = path if path.is_dir() else path.parent
        png_dir.mkdir(parents=True, exist_ok=True)
        for number in _numbers(pairs):
            if not 0 <= number < len(records):
                raise click.BadParameter(
                    f"record {number} does not exist (0..{len(records) - 1})", param_hint="--pairs"
                )
            record = records[number]
            picture = look.pair_picture(record, look.recompute_depth(folder, record))
            target = png_dir / f"{record.sequence}_{record.index_prev:06d}-{record.index_cur:06d}.png"
            _write_rgb(target, picture)
            click.echo(f"wrote {target}")
    if plot_path is not None:
        look.plot_trajectory(path, sequence, plot_path)
        click.echo(f"wrote {plot_path}")


def _numbers(text: str) -> list[int]:
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise click.BadParameter(f"expected numbers such as '0,10,100', found '{text}'", param_hint="--pairs") from None


def _write_rgb(path: Path, rgb) -> None:
    import cv2

    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise LabelgenError("cannot write the picture", path)


@main.command()
@click.argument("path", type=click.Path(path_type=Path))
@_friendly
def verify(path: Path) -> None:
    """Check every shard (CRCs, schema, record counts against the manifest); exit 1 naming the bad ones."""
    from labelgen import look

    if not path.exists():
        raise LabelgenError("no such shard or output folder", path)
    problems = look.verify(path)
    bad = {name: p for name, p in problems.items() if p}
    for name, p in sorted(bad.items()):
        for problem in p:
            click.echo(f"BAD {name}: {problem}")
    click.echo(
        f"{len(problems) - len(bad)} of {len(problems)} shard(s) are good"
        + ("; the next labelling run remakes the bad ones" if bad else "")
    )
    if bad:
        sys.exit(1)


@main.command("export-poses")
@click.argument("path", type=click.Path(path_type=Path))
@click.option("--seq", "sequence", default=None, help="Sequence (needed when the folder has several).")
@click.option("--out", type=click.Path(path_type=Path), required=True, help="Output pose file.")
@click.option("--tum", is_flag=True, help="TUM format (timestamp tx ty tz qx qy qz qw) instead of KITTI.")
@_friendly
def export_poses(path: Path, sequence: str | None, out: Path, tum: bool) -> None:
    """Write the chained label trajectory (KITTI or TUM format) for evo or the KITTI devkit."""
    from labelgen import look

    n = look.export_poses(path, sequence, out, tum)
    click.echo(f"wrote {n} poses to {out} ({'TUM' if tum else 'KITTI'} format)")


if __name__ == "__main__":
    main()
