"""Label whole sequences into shards: plan, skip what is finished, work in parallel, never lose work.

Each shard holds a contiguous range of frame pairs and is labelled from
scratch (the first pair of a shard has no previous motion), so its content
does not depend on the number of workers or on interruptions. Below the shard,
pair ranges keep every worker busy (labelgen.pieces); the workers are local
processes or Ray tasks (labelgen.workers, labelgen.ray_workers) and hand their
results back: this process alone writes the shards, atomically, and
``manifest.json``, which lists the finished ones with the config hash and code
version, so a rerun skips them and a changed config recomputes them. A lock
file keeps a second run out of the folder.

The shards of a sequence share one world frame (ShardInfo.start_pose, the Foxglove /tf): from
ground truth, which a worker reads itself, or without it from the label chain of the shards
before, which only this process sees in order (:class:`StartPoses`); a shard whose predecessor
is unfinished is written at once and given its start pose later, so no labelled shard waits in
memory.

``label_dataset(...)`` is the library entry point of a labelling run (the CLI
and the benchmarks call it): open the sequences, plan their shards, make the
unfinished ones, and return a :class:`RunSummary`.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import logging
import os
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

from labelgen import __version__
from labelgen.config import RunConfig, config_hash, load_config
from labelgen.core.configtree import to_dict
from labelgen.errors import LabelgenError
from labelgen.look import sequence_summary
from labelgen.pieces import ShardAssembly, plan_pieces
from labelgen.readers import open_sequence, reader_class
from labelgen.shard_job import STAGES, PieceResult, ShardJob, ShardStats, share_out, write_payload
from labelgen.shards import SUFFIXES, ShardInfo, encode_shard, read_info, restart_shard, verify_shard
from labelgen.shards.api import label_steps, write_atomically
from labelgen.shards.manifest import MANIFEST, ManifestText, file_digest, read_manifest
from labelgen.shards.mcap_format import chained_poses
from labelgen.workers import InlinePool, ProcessPool

log = logging.getLogger(__name__)

LOCK = ".labelgen.lock"
CONFIG = "config.json"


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


_HELD_LOCKS: set[int] = set()  # descriptors of the output-folder locks this process holds


def _close_locks_in_child() -> None:
    """A forked labelling worker closes its copies of the lock descriptors: the lock then ends with
    the run that took it, even if a worker outlives it (the parent's own descriptors stay locked)."""
    for fd in list(_HELD_LOCKS):
        with contextlib.suppress(OSError):
            os.close(fd)
    _HELD_LOCKS.clear()


os.register_at_fork(after_in_child=_close_locks_in_child)


class OutputFolder:
    """The output folder under an exclusive lock, with its manifest."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self._lock = None
        self._manifest_text = ManifestText()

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
        _HELD_LOCKS.add(self._lock.fileno())
        return self

    def __exit__(self, *exc) -> None:
        _HELD_LOCKS.discard(self._lock.fileno())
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
        _atomic_text(self.path / MANIFEST, self._manifest_text(manifest) + "\n")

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


# --- making the shards -------------------------------------------------------------------------------


@dataclass
class RunProgress:
    """What a run reports while it goes: the pair count once at the start (label_dataset), pairs done,
    shards skipped because they are finished, and the seconds of each stage (labelgen.shard_job.STAGES)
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
    digest = config_hash(cfg)
    manifest = folder.manifest()
    shards = manifest["shards"]
    folder.remove_temporary_files()
    results: dict[str, ShardStats] = {}
    todo = []
    starts = StartPoses(jobs)
    for job in jobs:
        if is_finished(shards.get(job.name), job, digest):
            results[job.name] = ShardStats.from_dict(shards[job.name]["stats"])
            progress.skipped.append(job.name)
            progress.on_pairs(job.last - job.first + 1)
            starts.finished_before(job, pending=shards[job.name].get("start_pose") == PENDING)
        else:
            shards.pop(job.name, None)
            todo.append(job)
    folder.save_manifest(manifest)

    def write(job: ShardJob, payload: bytes, stats: ShardStats, pending: bool) -> None:
        write_payload(job.path, payload)
        shards[job.name] = {
            "config_hash": digest,
            "code_version": __version__,
            "records": stats.pairs,
            "bytes": len(payload),
            "sha256": hashlib.sha256(payload).hexdigest(),
            "sequence": job.sequence,
            "first": job.first,
            "last": job.last,
            "stats": stats.to_dict(),
        } | ({"start_pose": PENDING} if pending else {})
        folder.save_manifest(manifest)
        results[job.name] = stats

    def give_starts(job: ShardJob) -> None:
        """job's end pose is known: restart the pending shards after it, in order."""
        for after in starts.pending_after(job):
            start = starts.start(after)
            payload, steps = _restarted(after.path, cfg.format, start)
            write(after, payload, ShardStats.from_dict(shards[after.name]["stats"]), pending=False)
            starts.written(after, start, steps)

    def start_of(job: ShardJob, info: ShardInfo) -> list | None:
        """job's start pose: the one its first piece knows, else the end of the shard before (None: unknown)."""
        return info.start_pose if info.start_pose is not None else starts.start(job)

    def finished(job: ShardJob, result: PieceResult) -> None:
        """Write a labelled shard: encoded by its worker, or placed here from its pieces' chunks."""
        began = time.perf_counter()
        info, payload = result.info, result.payload
        start = start_of(job, info)
        if info.start_pose is None and start is not None:
            if payload is None:
                info = _started(info, start)
            else:
                payload, _ = _restarted(payload, cfg.format, start)
        if payload is None:
            payload = encode_shard(result.records, info, cfg.format, cfg.image_codec, result.chunks)
        write(job, payload, result.stats, pending=start is None)
        progress.pair_seconds.extend(share_out(result.seconds, "shard", time.perf_counter() - began))
        starts.written(job, start, result.steps)
        if start is not None:
            give_starts(job)

    for job in starts.restartable():  # pending shards of an earlier run whose predecessor is on disk
        give_starts(starts.before(job))
    if todo:
        with _pool(todo, cfg, workers, ray, progress) as pool:
            make_shards(todo, pool, finished)
    return results


PENDING = "pending"  # a manifest entry's start_pose: written from the origin, its start pose yet to come


class StartPoses:
    """The start poses (ShardInfo.start_pose) of the shards of each sequence, in the driver.

    A worker knows a shard's start pose only from ground truth or at the sequence's first frame; for the
    other shards it is the label chain over every earlier pair, which is the end pose of the shard before
    (labelgen.shards.mcap_format.chained_poses from its own start pose over its T_prev_cur). This class
    keeps those end poses: of shards written in this run, and read back (start_pose and records) from
    shards an earlier run finished. A shard finished before its predecessor is written at once from the
    origin and listed as pending (manifest start_pose PENDING), so an interrupted run loses nothing; once
    its predecessor's end is known the driver restarts it (labelgen.shards.restart_shard: metadata and
    /tf only, the labels, images and previews are copied), in this run or the next.
    """

    def __init__(self, jobs: list[ShardJob]):
        self._before: dict[str, ShardJob] = {}
        self._after: dict[str, ShardJob] = {}
        for a, b in zip(jobs, jobs[1:], strict=False):
            if (a.dataset, a.root, a.sequence) == (b.dataset, b.root, b.sequence) and b.first == a.last + 1:
                self._before[b.name], self._after[a.name] = a, b
        self._ends: dict[str, list] = {}  # shard name -> pose of its last frame (the next shard's start)
        self._on_disk: dict[str, ShardJob] = {}  # finished earlier, end not read yet
        self._pending: dict[str, ShardJob] = {}  # written from the origin, start pose to come

    def before(self, job: ShardJob) -> ShardJob | None:
        return self._before.get(job.name)

    def finished_before(self, job: ShardJob, pending: bool) -> None:
        """job was finished by an earlier run (pending: without its start pose)."""
        (self._pending if pending else self._on_disk)[job.name] = job

    def start(self, job: ShardJob) -> list | None:
        """job's start pose from the shard before it, None while that is unknown (unfinished or pending)."""
        prev = self._before.get(job.name)
        if prev is None:
            return None
        if prev.name in self._on_disk:  # read once, then kept
            info = read_info(prev.path)
            if info.start_pose is not None:
                self.written(prev, info.start_pose, label_steps(prev.path))
            del self._on_disk[prev.name]
        return self._ends.get(prev.name)

    def written(self, job: ShardJob, start: list | None, steps: list) -> None:
        """job's shard is written from start (None: from the origin, pending) over its T_prev_cur steps."""
        if start is None:
            self._pending[job.name] = job
        else:
            self._pending.pop(job.name, None)
            self._ends[job.name] = chained_poses(start, steps)[-1].tolist()

    def pending_after(self, job: ShardJob):
        """The pending shards right after job, in order, as long as each one's predecessor has an end pose."""
        after = self._after.get(job.name)
        while after is not None and after.name in self._pending and self.start(after) is not None:
            yield after
            after = self._after.get(after.name)

    def restartable(self) -> list[ShardJob]:
        """Pending shards whose predecessor is finished and not pending itself: the first of each run of them."""
        return [
            job
            for job in list(self._pending.values())
            if self.before(job) is not None
            and self.before(job).name not in self._pending
            and self.start(job) is not None
        ]


def _started(info: ShardInfo, start: list) -> ShardInfo:
    """info with start as its start pose, chained from the labels, where it has none of its own."""
    return info if info.start_pose is not None else replace(info, start_pose=start, start_pose_source="labels")


def _restarted(shard: bytes | Path, fmt: str, start: list) -> tuple[bytes, list]:
    try:
        return restart_shard(shard, fmt, start, "labels")
    except ValueError as exc:
        raise LabelgenError(
            f"cannot give the shard its start pose: {exc}", shard if isinstance(shard, Path) else None
        ) from None


def _pool(todo: list[ShardJob], cfg: RunConfig, workers: int, ray: str | None, progress: RunProgress):
    """Ray tasks, local processes (no more than there are pieces), or this process when one piece is all."""
    if ray is not None:
        from labelgen.ray_workers import RayPool

        return RayPool(ray, cfg, progress.on_pairs)
    pieces = len(plan_pieces(todo, workers))
    if workers > 1 and pieces > 1:
        return ProcessPool(min(workers, pieces), cfg, progress.on_pairs)
    return InlinePool(cfg, progress.on_pairs)


def make_shards(todo: list[ShardJob], pool, finished: Callable[[ShardJob, PieceResult], None]) -> None:
    """Label the shards in pieces planned for the pool's workers; finished(job, result) gets each shard,
    in the order they are complete. Once every piece is back and none is to be labelled again, the pool
    is told (pool.release()) before the last shards are written, so that it can let its workers go
    meanwhile."""
    pieces = plan_pieces(todo, pool.workers)
    assemblies = {
        job.name: ShardAssembly(job, sorted((p for p in pieces if p.shard is job), key=lambda p: p.first))
        for job in todo
    }
    for piece in pieces:
        pool.submit(piece)
    out, waiting = len(pieces), len(assemblies)  # pieces handed out and not back yet; shards to finish
    while waiting:
        done = []
        for result in pool.finished():
            out -= 1
            assembly = assemblies[result.piece.shard.name]
            for piece in assembly.add(result):
                pool.submit(piece)
                out += 1
            if assembly.done:
                done.append(assembly)
        if not out:
            pool.release()
        for assembly in done:
            finished(assembly.shard, assembly.result())
            waiting -= 1


# --- the entry point -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class RunSummary:
    """What a labelling run made: one row of figures per sequence (:func:`labelgen.look.sequence_summary`,
    in selection order), each reader's IMU status, the shards skipped as finished, and the output folder.
    seconds: the median seconds per pair of each stage (labelgen.shard_job.STAGES) over the timed_pairs
    pairs this run labelled, and under 'pair' the median of their sums (empty when it labelled none)."""

    out: Path
    rows: list[dict]
    imu_status: dict[str, str]
    skipped: list[str]
    seconds: dict[str, float] = field(default_factory=dict)
    timed_pairs: int = 0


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
    cfg = config if config is not None else load_config()
    reader_options = dict(reader_options or {})
    progress = progress if progress is not None else RunProgress()
    root, out = Path(root), Path(out)
    names = list(sequences) if sequences else reader_class(dataset).sequences(root)
    readers = {name: open_sequence(dataset, root, name, **reader_options, colour=cfg.colour) for name in names}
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


def stage_medians(pair_seconds: list[dict[str, float]]) -> dict[str, float]:
    """RunSummary.seconds of the pairs' stage seconds (one dict per pair)."""
    if not pair_seconds:
        return {}
    stages = [s for s in STAGES if any(s in p for p in pair_seconds)]
    medians = {s: statistics.median(p.get(s, 0.0) for p in pair_seconds) for s in stages}
    return medians | {"pair": statistics.median(sum(p.values()) for p in pair_seconds)}


def _provenance(dataset: str, root: Path, names: list[str], readers: dict, reader_options: dict) -> dict:
    """What config.json records beside the config: where the data came from and how it was read."""
    return {
        "dataset": dataset,
        "root": str(Path(root).resolve()),
        "sequences": names,
        "sequence_keys": {r.sequence: name for name, r in readers.items()},
        "reader_options": {k: str(Path(v).resolve()) if v is not None else "None" for k, v in reader_options.items()},
    }
