"""The ``labelgen`` command line: parses, builds config, calls the library, reports.

Known errors (LabelgenError) end in one line on stderr and exit code 1.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import click

from labelgen import __version__
from labelgen.cli_options import (
    DATA_ROOTS,
    dataset_root,
    friendly,
    label_options,
    label_overrides,
    synth_options,
    synth_overrides,
)
from labelgen.console import Progress, VerbosityGroup, pose_format_option
from labelgen.errors import LabelgenError

log = logging.getLogger(__name__)


@click.group(cls=VerbosityGroup, base_level=logging.WARNING, log_format="%(levelname)s %(name)s: %(message)s")
@click.version_option(__version__, prog_name="labelgen")
def main() -> None:
    """DeepVIO label generation: stereo + IMU recordings -> supervision labels.

    Every command takes -v/-q (more or less log output) after its name.
    """


@main.command()
@synth_options
@friendly
def synth(out: Path, layout: str, frames: int, workers: int, force: bool, **options) -> None:
    """Render a synthetic stereo + IMU sequence with exact ground truth.

    Writes the real KITTI (sequences/00, poses/00.txt, raw/ oxts), KITTI raw
    drive (--layout kitti-raw: DATE/DRIVE_sync, DRIVE_extract) or EuRoC (mav0/)
    layout, so `labelgen kitti`/`kitti-raw`/`euroc` and the readers take it
    unchanged, plus truth/ (per frame: depth, disparity, flow to the next
    frame, dynamic mask, object ids; IMU states with true biases) and
    meta.json. --width/--height alone scale the preset camera's intrinsics.
    --speed, --gyro-bias and --accel-bias take random:... to draw one value
    per sequence from its seed; --extrinsic-jitter moves the IMU likewise.
    Example: labelgen synth --out datasets/synthetic/kitti_like
    """
    from labelgen.synth.config import SynthConfig
    from labelgen.synth.sequence import already_rendered, format_summary, render_sequence

    cfg = SynthConfig.preset(layout, frames=frames, **synth_overrides(options))
    cfg.validate()
    if not force and already_rendered(out, cfg):
        click.echo(f"{out} already holds this sequence (same config); nothing to do (--force renders it again)")
        return
    with Progress("rendering frames", total=cfg.frames, unit="frames") as bar:
        summary = render_sequence(cfg, out, workers=workers, progress=bar.update)
    click.echo(format_summary(summary, out))


@main.command()
@click.argument("dataset", type=click.Choice(["kitti", "kitti-raw", "euroc", "synthetic"]))
@click.option(
    "--root",
    type=click.Path(path_type=Path),
    default=None,
    show_default="datasets/DATASET, as datasets/README.md",
    help="Dataset root folder.",
)
@click.option(
    "--seq",
    "selection",
    default=None,
    help="Sequences, e.g. '00-08' or '00,02,05-07' (KITTI), 'MH_01_easy,V1_01_easy' (EuRoC); default all.",
)
@click.option(
    "--raw-root",
    type=click.Path(path_type=Path),
    default=None,
    show_default="datasets/kitti_raw if it exists",
    help="KITTI raw folder (IMU).",
)
@click.option(
    "--imu-mat-dir",
    type=click.Path(path_type=Path),
    default=None,
    help="KITTI: folder of pre-resampled XX.mat IMU files (instead of raw oxts).",
)
@friendly
def info(dataset: str, root: Path, selection: str | None, raw_root: Path | None, imu_mat_dir: Path | None) -> None:
    """Summarise dataset sequences as the readers see them (frames, calibration, IMU, ground truth)."""
    from labelgen.core.selection import parse_selection
    from labelgen.readers import open_sequence, reader_class

    root = dataset_root(dataset, root)
    names = parse_selection(selection) if selection else reader_class(dataset).sequences(root)
    options = {"raw_root": _raw_root(raw_root, imu_mat_dir), "imu_mat_dir": imu_mat_dir} if dataset == "kitti" else {}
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


def _label(dataset: str, root: Path, reader_options: dict, options: dict) -> None:
    from labelgen.config import load_config
    from labelgen.core.selection import parse_selection
    from labelgen.report.table import format_table, format_timing
    from labelgen.run import RunProgress, label_dataset

    cfg = load_config(options["config_file"], label_overrides(options))
    root = dataset_root(dataset, root)
    selection = options["selection"]
    with Progress("labelling pairs") as bar:
        summary = label_dataset(
            dataset,
            root,
            options["out"] or Path("labels") / dataset,
            sequences=parse_selection(selection) if selection else None,
            reader_options=reader_options,
            config=cfg,
            workers=options["workers"],
            progress=RunProgress(on_start=bar.start, on_pairs=bar.update),
            ray=options["ray_address"],
        )
    if summary.skipped:
        log.info("skipped %d finished shard(s) with the same config", len(summary.skipped))
    click.echo(format_table(summary.rows))
    click.echo(format_timing(summary.seconds, summary.timed_pairs))
    for sequence, status in summary.imu_status.items():
        click.echo(f"{sequence} IMU: {status}")
    click.echo(f"shards and manifest in {summary.out}")


def _raw_root(raw_root: Path | None, imu_mat_dir: Path | None) -> Path | None:
    """--raw-root, or the KITTI raw root of datasets/README.md where that folder exists (and no --imu-mat-dir)."""
    default = DATA_ROOTS["kitti-raw"][0]
    return default if raw_root is None and imu_mat_dir is None and default.is_dir() else raw_root


@main.command()
@click.option(
    "--root",
    type=click.Path(path_type=Path),
    default=DATA_ROOTS["kitti"][0],
    show_default=True,
    help="KITTI odometry folder (sequences/).",
)
@click.option(
    "--raw-root",
    type=click.Path(path_type=Path),
    default=None,
    show_default="datasets/kitti_raw if it exists",
    help="KITTI raw folder for the IMU.",
)
@click.option("--imu-mat-dir", type=click.Path(path_type=Path), default=None, help="Folder of pre-resampled XX.mat.")
@label_options
@friendly
def kitti(root: Path, raw_root: Path | None, imu_mat_dir: Path | None, **options) -> None:
    """Label KITTI odometry sequences (IMU from KITTI raw: --raw-root, or datasets/kitti_raw where it exists)."""
    _label("kitti", root, {"raw_root": _raw_root(raw_root, imu_mat_dir), "imu_mat_dir": imu_mat_dir}, options)


@main.command("kitti-raw")
@click.option(
    "--root",
    type=click.Path(path_type=Path),
    default=DATA_ROOTS["kitti-raw"][0],
    show_default=True,
    help="KITTI raw folder (DATE/DATE_drive_NNNN_sync).",
)
@label_options(
    selection=("--drive", "--seq"), what="Drives", seq_example="'2011_09_26_drive_0001,2011_09_26_drive_0002'"
)
@friendly
def kitti_raw(root: Path, **options) -> None:
    """Label KITTI raw drives (_sync); IMU from DRIVE_extract oxts (100 Hz) when present, else the 10 Hz sync
    oxts; ground truth from the oxts GPS/INS interpolated to the image stamps."""
    _label("kitti-raw", root, {}, options)


@main.command()
@click.option(
    "--root",
    type=click.Path(path_type=Path),
    default=DATA_ROOTS["euroc"][0],
    show_default=True,
    help="Folder of EuRoC sequences (mav0/).",
)
@label_options(seq_example="'MH_01_easy' or 'MH_01_easy,V1_01_easy'")
@friendly
def euroc(root: Path, **options) -> None:
    """Label EuRoC MAV sequences (ASL layout)."""
    _label("euroc", root, {}, options)


@main.command("synthetic")
@click.option(
    "--root",
    type=click.Path(path_type=Path),
    default=DATA_ROOTS["synthetic"][0],
    show_default=True,
    help="Folder of `labelgen synth` outputs.",
)
@label_options(seq_example="'street_a,heldout' (folder names)")
@friendly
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
@friendly
def inspect(
    path: Path, as_json: bool, png_dir: Path | None, pairs: str, plot_path: Path | None, sequence: str | None
) -> None:
    """Summarise a shard or an output folder; optionally write pictures and a trajectory plot."""
    import json

    from labelgen.report.pictures import pair_picture, recompute_depth
    from labelgen.report.summary import format_summary, summarise
    from labelgen.report.trajectory import plot_trajectory, sequence_records

    summary = summarise(path)
    click.echo(json.dumps(summary, indent=2) if as_json else format_summary(summary))
    if png_dir is not None:
        records = sequence_records(path, sequence)
        folder = path if path.is_dir() else path.parent
        png_dir.mkdir(parents=True, exist_ok=True)
        for number in _numbers(pairs):
            if not 0 <= number < len(records):
                raise click.BadParameter(
                    f"record {number} does not exist (0..{len(records) - 1})", param_hint="--pairs"
                )
            record = records[number]
            picture = pair_picture(record, recompute_depth(folder, record))
            target = png_dir / f"{record.sequence}_{record.index_prev:06d}-{record.index_cur:06d}.png"
            _write_rgb(target, picture)
            click.echo(f"wrote {target}")
    if plot_path is not None:
        plot_trajectory(path, sequence, plot_path)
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
@friendly
def verify(path: Path) -> None:
    """Check every shard (CRCs, schema, record counts against the manifest); exit 1 naming the bad ones."""
    from labelgen.report.summary import verify as verify_shards

    if not path.exists():
        raise LabelgenError("no such shard or output folder", path)
    problems = verify_shards(path)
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
@click.option("--seq", "sequences", default=None, help="Sequence(s), comma-separated (default: every one).")
@click.option(
    "--out",
    type=click.Path(path_type=Path),
    required=True,
    help="Output folder: one <sequence>.txt (KITTI) or <sequence>.tum (TUM) per sequence.",
)
@pose_format_option("KITTI (12 numbers per line, one pose per frame) or TUM (timestamp tx ty tz qx qy qz qw).")
@click.option("--tum", is_flag=True, hidden=True, help="Deprecated: --pose-format tum.")
@friendly
def export_poses(path: Path, sequences: str | None, out: Path, fmt: str, tum: bool) -> None:
    """Write the chained label trajectories (KITTI or TUM format) for evo or the KITTI devkit."""
    from labelgen.report.trajectory import export_poses as write_poses
    from labelgen.report.trajectory import label_sequences

    if tum:
        click.echo("warning: --tum is deprecated; use --pose-format tum", err=True)
        fmt = "tum"
    if out.suffix in (".txt", ".tum") and not out.is_dir():  # the older spelling: --out is the pose file
        click.echo(
            f"warning: --out FILE is deprecated; --out is a folder (it gets <sequence>.{fmt_suffix(fmt)})", err=True
        )
        n = write_poses(path, sequences, out, fmt == "tum")
        click.echo(f"wrote {n} poses to {out} ({fmt.upper()} format)")
        return
    names = sequences.split(",") if sequences else label_sequences(path)
    for name in names:
        file = out / f"{name}.{fmt_suffix(fmt)}"
        n = write_poses(path, name, file, fmt == "tum")
        click.echo(f"wrote {n} poses to {file} ({fmt.upper()} format)")


def fmt_suffix(fmt: str) -> str:
    """File suffix of a pose format, as trainer eval names its pose files."""
    return "tum" if fmt == "tum" else "txt"


if __name__ == "__main__":
    main()
