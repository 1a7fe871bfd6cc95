"""The driver of a labelling run: open the sequences, plan their shards once, label the unfinished ones
in pieces and write each as it is complete, in one loop::

    for job, result in assemble(pool, pieces):
        output.write(job, result)

``label_dataset(...)`` is the library entry point (the CLI and the benchmarks call it); it returns a
:class:`RunSummary`.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from labelgen.config import RunConfig, load_config
from labelgen.errors import ConfigError
from labelgen.readers import open_sequence, reader_class
from labelgen.run.jobs import PieceJob, ShardJob, plan_shards
from labelgen.run.local_pool import InlinePool, ProcessPool
from labelgen.run.output import OutputFolder
from labelgen.run.pieces import assemble, plan_pieces
from labelgen.run.ray_pool import RayPool, check_address
from labelgen.run.records import ShardStats
from labelgen.run.summary import RunSummary, sequence_summary, stage_medians
from labelgen.run.writer import ShardWriter
from labelgen.stages.guess import NEEDS_IMU


@dataclass
class RunProgress:
    """What a run reports while it goes: the pair count once at the start (label_dataset), pairs done,
    shards skipped because they are finished, and the seconds of each stage (labelgen.run.label.STAGES)
    of every pair it labels, the driver's encoding and writing of a shard shared out over its pairs."""

    on_pairs: Callable[[int], None] = lambda n: None
    on_start: Callable[[int], None] = lambda n: None
    skipped: list[str] = field(default_factory=list)
    pair_seconds: list[dict[str, float]] = field(default_factory=list)  # per pair labelled, its stages


def run_jobs(
    jobs: list[ShardJob],
    cfg: RunConfig,
    folder: OutputFolder,
    workers: int,
    progress: RunProgress,
    ray: str | None = None,
) -> dict[str, ShardStats]:
    """Make every unfinished shard; returns the stats of every shard (finished ones from the manifest).

    The shards are labelled in pieces by workers local processes, or by Ray tasks on the cluster at
    ray; this process alone writes shards and manifest.
    """
    output = ShardWriter(folder, jobs, cfg, progress)
    output.restart_pending()
    if output.todo:
        with open_pool(output.todo, cfg, workers, ray, progress.on_pairs) as (pool, pieces):
            for job, result in assemble(pool, pieces):
                output.write(job, result)
    return output.stats


@contextlib.contextmanager
def open_pool(
    todo: list[ShardJob], cfg: RunConfig, workers: int, ray: str | None, on_pairs: Callable[[int], None]
) -> Iterator[tuple[object, list[PieceJob]]]:
    """(the pool, entered; the pieces of the shards todo planned for its workers): Ray tasks, local
    processes (no more than there are pieces), or this process when one piece is all."""
    if ray is not None:
        with RayPool(ray, cfg, on_pairs) as pool:  # its workers are the cluster's CPUs
            yield pool, plan_pieces(todo, pool.workers)
        return
    pieces = plan_pieces(todo, workers)
    if workers > 1 and len(pieces) > 1:
        local = ProcessPool(min(workers, len(pieces)), cfg, on_pairs)
    else:
        local = InlinePool(cfg, on_pairs)
    with local as pool:
        yield pool, pieces


def label_dataset(
    dataset: str,
    root: str | Path,
    out: str | Path,
    *,
    sequences: list[str] | None = None,
    reader_options: dict | None = None,
    config: RunConfig | None = None,
    workers: int = 1,
    progress: RunProgress | None = None,
    ray: str | None = None,
) -> RunSummary:
    """Label sequences of one dataset into shards under out (a rerun skips finished shards).

    dataset: a reader name (labelgen.readers.READERS); sequences: the reader's sequence keys (None: all
    it finds under root); reader_options: keyword arguments of the reader (e.g. KITTI raw_root);
    config: the labelling config (None: the defaults); workers: labelling processes; ray: run the
    labelling as tasks on the Ray cluster at this address ('auto' or the head's HOST:PORT) instead,
    with as many at a time as it has CPUs (workers does not apply). Every node must see root (and the
    reader's folders) at the same path; only this process writes into out.
    """
    if ray is not None:
        check_address(ray)
    cfg = config if config is not None else load_config()
    reader_options = dict(reader_options or {})
    progress = progress if progress is not None else RunProgress()
    root, out = Path(root), Path(out)
    names = list(sequences) if sequences else reader_class(dataset).sequences(root)
    # each sequence opened once here, for its length, name and IMU status (the summary's, also for
    # shards finished before); the workers open it again for their pieces
    readers = {name: open_sequence(dataset, root, name, **reader_options, colour=cfg.colour) for name in names}
    _check_guess(cfg, readers.values())
    # the jobs name folders by absolute paths: a worker on another machine opens them
    where = {k: v.resolve() if isinstance(v, Path) else v for k, v in reader_options.items()}
    jobs = {
        name: plan_shards(dataset, root.resolve(), name, where, len(r), out, cfg, name=r.sequence)
        for name, r in readers.items()
    }
    progress.on_start(sum(job.last - job.first + 1 for js in jobs.values() for job in js))
    with OutputFolder(out) as folder:
        folder.save_config(cfg, _provenance(dataset, root, names, readers, reader_options))
        stats = run_jobs([j for js in jobs.values() for j in js], cfg, folder, workers, progress, ray=ray)
    rows = [sequence_summary(readers[name].sequence, [stats[j.name] for j in jobs[name]]) for name in names]
    imu = {r.sequence: r.imu_status for r in readers.values()}
    seconds, timed = stage_medians(progress.pair_seconds), len(progress.pair_seconds)
    return RunSummary(out, rows, imu, list(progress.skipped), seconds=seconds, timed_pairs=timed)


def _check_guess(cfg: RunConfig, readers) -> None:
    """ConfigError before anything is written when the guess needs the IMU (NEEDS_IMU) and a sequence
    lacks it or its camera-IMU calibration: from constant velocity alone (which starts from no motion),
    ICP settles on almost no motion and the labels are wrong by a whole step."""
    guess = cfg.labels.registration.guess
    if guess not in NEEDS_IMU:
        return
    for reader in readers:
        if reader.T_cam_imu is None:
            raise ConfigError(
                f"--guess {guess} (labels.registration.guess) needs the IMU and the camera-IMU calibration, which "
                f"{reader.dataset} {reader.sequence} lacks ({reader.imu_status}); give its IMU (KITTI: --raw-root) "
                "or use --guess pnp"
            )


def _provenance(dataset: str, root: Path, names: list[str], readers: dict, reader_options: dict) -> dict:
    """What config.json records beside the config: where the data came from and how it was read."""
    return {
        "dataset": dataset,
        "root": str(Path(root).resolve()),
        "sequences": names,
        "sequence_keys": {r.sequence: name for name, r in readers.items()},
        "reader_options": {k: str(Path(v).resolve()) if v is not None else "None" for k, v in reader_options.items()},
    }
