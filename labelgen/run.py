"""Label whole sequences into shards: plan, skip what is finished, work in parallel, never lose work.

Each shard holds a contiguous range of frame pairs and is labelled from
scratch by one worker (the first pair of a shard has no previous motion), so
its content does not depend on the number of workers or on interruptions.
Shards are written atomically; ``manifest.json`` lists the finished ones
with the config hash and code version, so a rerun skips them and a changed
config recomputes them. A lock file keeps a second run out of the folder.

``label_dataset(...)`` is the library entry point of a labelling run (the CLI
and the benchmarks call it): open the sequences, plan their shards, make the
unfinished ones, and return a :class:`RunSummary`.
"""

from __future__ import annotations

import fcntl
import json
import logging
import multiprocessing as mp
import os
import queue
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from labelgen import __version__
from labelgen.config import RunConfig, config_hash, load_config
from labelgen.core.configtree import to_dict
from labelgen.errors import LabelgenError
from labelgen.look import sequence_summary
from labelgen.readers import open_sequence, reader_class
from labelgen.shard_job import ShardStats, label_range
from labelgen.shards import SUFFIXES, verify_shard
from labelgen.shards.api import write_atomically
from labelgen.shards.manifest import MANIFEST, file_digest, read_manifest

log = logging.getLogger(__name__)

LOCK = ".labelgen.lock"
CONFIG = "config.json"


@dataclass(frozen=True)
class ShardJob:
    """One shard to make: pairs (k-1, k) for first <= k <= last of one sequence."""

    dataset: str
    root: str
    sequence: str
    reader_options: dict
    first: int
    last: int
    path: Path

    @property
    def name(self) -> str:
        return self.path.name


def plan_shards(
    dataset: str,
    root: Path,
    sequence: str,
    reader_options: dict,
    n_frames: int,
    out: Path,
    cfg: RunConfig,
    name: str | None = None,
) -> list[ShardJob]:
    """Cut pairs 1..n_frames-1 into shards of cfg.shard_size pairs.

    sequence is the key the reader opens ('.' for a folder that is itself the
    sequence); files are named after `name`, the reader's sequence name.
    """
    stem = name or sequence
    jobs = []
    for first in range(1, n_frames, cfg.shard_size):
        last = min(first + cfg.shard_size - 1, n_frames - 1)
        path = out / f"{stem}_{first:06d}-{last:06d}.{cfg.format}"
        jobs.append(ShardJob(dataset, str(root), sequence, reader_options, first, last, path))
    return jobs


class OutputFolder:
    """The output folder under an exclusive lock, with its manifest."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self._lock = None

    def __enter__(self) -> OutputFolder:
        if self.path.exists() and not self.path.is_dir():
            raise LabelgenError("the output folder is an existing file; expected a folder", self.path)
        try:
            self.path.mkdir(parents=True, exist_ok=True)
            # opened without truncating: a run that loses the race must not wipe the holder's PID
            self._lock = os.fdopen(os.open(self.path / LOCK, os.O_RDWR | os.O_CREAT, 0o644), "r+")
        except OSError as exc:
            raise LabelgenError(f"cannot create or write the output folder ({exc.strerror})", self.path) from None
        try:
            fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = self._lock.read().strip()
            self._lock.close()
            raise LabelgenError(
                f"another labelgen run is using this output folder (its lock is held by PID {holder or '?'})",
                self.path,
            ) from None
        self._lock.truncate(0)
        self._lock.write(f"{os.getpid()}\n")
        self._lock.flush()
        return self

    def __exit__(self, *exc) -> None:
        fcntl.flock(self._lock, fcntl.LOCK_UN)
        self._lock.close()

    def manifest(self) -> dict:
        """The manifest ({"shards": {}} when there is none); ShardFormatError naming it when malformed."""
        return read_manifest(self.path) or {"shards": {}}

    def remove_temporary_files(self) -> None:
        """Leftovers of an interrupted run (shards and manifest being written when it died)."""
        for tmp in self.path.glob("*.tmp"):
            if tmp.name.startswith((MANIFEST, CONFIG)) or any(f"{s}." in tmp.name for s in SUFFIXES):
                tmp.unlink(missing_ok=True)

    def save_manifest(self, manifest: dict) -> None:
        _atomic_text(self.path / MANIFEST, json.dumps(manifest, indent=1, sort_keys=True) + "\n")

    def save_config(self, cfg: RunConfig, extra: dict) -> None:
        _atomic_text(self.path / CONFIG, json.dumps({"config": to_dict(cfg), **extra}, indent=2, sort_keys=True) + "\n")


def _atomic_text(path: Path, text: str) -> None:
    """Write text to path through a temporary file and a rename; a failure leaves path as it was."""
    write_atomically(path, lambda f: f.write(text), binary=False)


def is_finished(entry: dict | None, job: ShardJob, digest: str) -> bool:
    """A shard counts as done when the manifest lists it with this config and code, and the file has the
    listed size and content digest (a shard corrupted in place is remade).

    An entry written before digests were recorded is adopted when every CRC of its shard holds: its
    digest is added to the entry.
    """
    if not (
        entry is not None
        and entry.get("config_hash") == digest
        and entry.get("code_version") == __version__
        and job.path.is_file()
        and job.path.stat().st_size == entry.get("bytes")
    ):
        return False
    if "sha256" not in entry:
        if verify_shard(job.path, expected_records=entry.get("records")):
            return False
        entry["sha256"] = file_digest(job.path)
        return True
    return file_digest(job.path) == entry["sha256"]


# --- workers ---------------------------------------------------------------------------------------

_TICKS: mp.Queue | None = None


def _init_worker(ticks, threads: int) -> None:
    global _TICKS
    _TICKS = ticks
    import cv2
    import open3d as o3d

    o3d.utility.set_max_threads(threads)
    cv2.setNumThreads(threads)


def _run_job(args: tuple[ShardJob, RunConfig]) -> tuple[str, ShardStats]:
    job, cfg = args
    stats = label_range(job, cfg, tick=(lambda: _TICKS.put(1)) if _TICKS is not None else None)
    return job.name, stats


@dataclass
class RunProgress:
    """What a run reports while it goes: the pair count once at the start (label_dataset), pairs done,
    and shards skipped because they are finished."""

    on_pairs: Callable[[int], None] = lambda n: None
    on_start: Callable[[int], None] = lambda n: None
    skipped: list[str] = field(default_factory=list)


def run_jobs(
    jobs: list[ShardJob], cfg: RunConfig, folder: OutputFolder, workers: int, progress: RunProgress
) -> dict[str, ShardStats]:
    """Make every unfinished shard; returns the stats of every shard (finished ones from the manifest)."""
    digest = config_hash(cfg)
    manifest = folder.manifest()
    shards = manifest["shards"]
    folder.remove_temporary_files()
    results: dict[str, ShardStats] = {}
    todo = []
    for job in jobs:
        if is_finished(shards.get(job.name), job, digest):
            results[job.name] = ShardStats.from_dict(shards[job.name]["stats"])
            progress.skipped.append(job.name)
            progress.on_pairs(job.last - job.first + 1)
        else:
            shards.pop(job.name, None)
            todo.append(job)
    folder.save_manifest(manifest)

    def finished(name: str, stats: ShardStats) -> None:
        job = next(j for j in todo if j.name == name)
        shards[name] = {
            "config_hash": digest,
            "code_version": __version__,
            "records": stats.pairs,
            "bytes": job.path.stat().st_size,
            "sha256": file_digest(job.path),
            "sequence": job.sequence,
            "first": job.first,
            "last": job.last,
            "stats": stats.to_dict(),
        }
        folder.save_manifest(manifest)
        results[name] = stats

    if workers <= 1 or len(todo) <= 1:
        _init_worker(None, 1)  # one thread per labelling process keeps the results bit-reproducible
        for job in todo:
            finished(job.name, label_range(job, cfg, tick=lambda: progress.on_pairs(1)))
        return results
    ctx = mp.get_context("spawn")
    ticks = ctx.Queue()
    with ctx.Pool(workers, initializer=_init_worker, initargs=(ticks, 1)) as pool:
        pending = pool.imap_unordered(_run_job, [(job, cfg) for job in todo])
        done = 0
        while done < len(todo):
            _drain(ticks, progress)
            try:
                name, stats = pending.next(timeout=0.2)
            except mp.TimeoutError:
                continue
            finished(name, stats)
            done += 1
        _drain(ticks, progress)
    return results


def _drain(ticks, progress: RunProgress) -> None:
    n = 0
    while True:
        try:
            n += ticks.get_nowait()
        except queue.Empty:
            break
    if n:
        progress.on_pairs(n)


# --- the entry point -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class RunSummary:
    """What a labelling run made: one row of figures per sequence (:func:`labelgen.look.sequence_summary`,
    in selection order), each reader's IMU status, the shards skipped as finished, and the output folder."""

    out: Path
    rows: list[dict]
    imu_status: dict[str, str]
    skipped: list[str]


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
) -> RunSummary:
    """Label sequences of one dataset into shards under out (a rerun skips finished shards).

    dataset: a reader name (labelgen.readers.READERS); sequences: the reader's sequence keys (None: all
    it finds under root); reader_options: keyword arguments of the reader (e.g. KITTI raw_root);
    config: the labelling config (None: the defaults); workers: labelling processes.
    """
    cfg = config if config is not None else load_config()
    reader_options = dict(reader_options or {})
    progress = progress if progress is not None else RunProgress()
    root, out = Path(root), Path(out)
    names = list(sequences) if sequences else reader_class(dataset).sequences(root)
    readers = {name: open_sequence(dataset, root, name, **reader_options, colour=cfg.colour) for name in names}
    jobs = {
        name: plan_shards(dataset, root, name, reader_options, len(r), out, cfg, name=r.sequence)
        for name, r in readers.items()
    }
    progress.on_start(sum(job.last - job.first + 1 for js in jobs.values() for job in js))
    with OutputFolder(out) as folder:
        folder.save_config(cfg, _provenance(dataset, root, names, readers, reader_options))
        stats = run_jobs([j for js in jobs.values() for j in js], cfg, folder, workers, progress)
    rows = [sequence_summary(readers[name].sequence, [stats[j.name] for j in jobs[name]]) for name in names]
    imu = {r.sequence: r.imu_status for r in readers.values()}
    return RunSummary(out=out, rows=rows, imu_status=imu, skipped=list(progress.skipped))


def _provenance(dataset: str, root: Path, names: list[str], readers: dict, reader_options: dict) -> dict:
    """What config.json records beside the config: where the data came from and how it was read."""
    return {
        "dataset": dataset,
        "root": str(Path(root).resolve()),
        "sequences": names,
        "sequence_keys": {r.sequence: name for name, r in readers.items()},
        "reader_options": {k: str(Path(v).resolve()) if v is not None else "None" for k, v in reader_options.items()},
    }
