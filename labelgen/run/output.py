"""The output folder of a labelling run: its lock, ``manifest.json`` and ``config.json``, and the one
place a shard is written (:meth:`OutputFolder.write_shard`: the file, atomically, then its manifest entry).

The manifest lists the finished shards with the config hash and code version (:func:`manifest_entry`),
so that a rerun skips them (:func:`is_finished`) and a changed config recomputes them. A lock file keeps
a second run out of the folder; written at the start of every run, it also marks the folder as labelgen's:
a run writes only into a new or empty folder or one holding that file, never into another program's
(a training run, a dataset root). A run that fails before its first shard takes away what it wrote.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
from pathlib import Path

from labelgen import __version__
from labelgen.config import RunConfig
from labelgen.core.configtree import to_dict
from labelgen.errors import LabelgenError, ShardFormatError
from labelgen.run.jobs import ShardJob
from labelgen.run.records import ShardStats
from labelgen.shards import SUFFIXES, shard_files, verify_shard
from labelgen.shards.api import manifest_problems, write_atomically
from labelgen.shards.manifest import MANIFEST, ManifestText, read_manifest

LOCK = ".labelgen.lock"
CONFIG = "config.json"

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
        self._fresh = _fresh_or_ours(self.path)
        try:
            self.path.mkdir(parents=True, exist_ok=True)
            # opened without truncating: a run that loses the race must not wipe the holder's PID
            self._lock = os.fdopen(os.open(self.path / LOCK, os.O_RDWR | os.O_CREAT, 0o644), "r+")
        except OSError as exc:
            if self._fresh == "new":
                with contextlib.suppress(OSError):
                    self.path.rmdir()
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

    def __exit__(self, kind, *exc) -> None:
        if kind is not None and self._fresh is not None:
            self._take_away_unfinished()
        _HELD_LOCKS.discard(self._lock.fileno())
        fcntl.flock(self._lock, fcntl.LOCK_UN)
        self._lock.close()

    def _take_away_unfinished(self) -> None:
        """After a failed run in a folder that was new or empty: remove what the run wrote (config,
        manifest, lock, temporary files) unless it finished a shard, and the folder itself if the run
        made it, so that a failure leaves no folder that looks like labels."""
        with contextlib.suppress(ShardFormatError, OSError):
            if self.manifest()["shards"] or shard_files(self.path):
                return
        self.remove_temporary_files()
        for name in (CONFIG, MANIFEST, LOCK):
            with contextlib.suppress(OSError):
                (self.path / name).unlink(missing_ok=True)
        if self._fresh == "new":
            with contextlib.suppress(OSError):
                self.path.rmdir()  # only when empty now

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

    def write_shard(self, manifest: dict, job: ShardJob, payload: bytes, entry: dict) -> None:
        """Write the shard's bytes at job.path, then list it in manifest (under job.name) and save that."""
        write_payload(job.path, payload)
        manifest["shards"][job.name] = entry
        self.save_manifest(manifest)


def _fresh_or_ours(path: Path) -> str | None:
    """'new' for a folder that does not exist, 'empty' for an empty one, None for one a labelling run
    made (it holds the lock file); LabelgenError naming the folder and some of what it holds for any
    other, which may be another program's (a training run's config.json) or a dataset."""
    if not path.exists():
        return "new"
    try:
        names = sorted(p.name for p in path.iterdir())
    except OSError as exc:
        raise LabelgenError(f"cannot read the output folder ({exc.strerror})", path) from None
    if not names:
        return "empty"
    if LOCK in names:
        return None
    shown = ", ".join(names[:4]) + (f" and {len(names) - 4} more" if len(names) > 4 else "")
    raise LabelgenError(
        f"not an output folder of labelgen (it holds {shown}, and no {LOCK}); label into a new or empty "
        "folder, or one that labelgen wrote",
        path,
    )


def _atomic_text(path: Path, text: str) -> None:
    """Write text to path through a temporary file and a rename; a failure leaves path as it was and is a
    LabelgenError naming the file (a full disk, a file size limit, a folder made read-only meanwhile)."""
    try:
        write_atomically(path, lambda f: f.write(text), binary=False)
    except OSError as exc:
        raise LabelgenError(f"cannot write {path.name} ({exc.strerror or exc}); it is left as it was", path) from None


def write_payload(path: Path, payload: bytes) -> None:
    """Write a shard's bytes atomically; LabelgenError naming the shard when the system refuses."""
    try:
        write_atomically(path, lambda f: f.write(payload))
    except OSError as exc:  # a full disk, a file size limit, a folder made read-only meanwhile
        raise LabelgenError(f"cannot write the shard ({exc.strerror or exc}); no partial file is left", path) from None


def manifest_entry(job: ShardJob, payload: bytes, stats: ShardStats, digest: str, start_pose: str | None) -> dict:
    """The manifest entry of job's shard of these bytes, labelled with the config of hash digest;
    start_pose: labelgen.run.start_poses.PENDING when the shard still waits for its start pose, else None."""
    return {
        "config_hash": digest,
        "code_version": __version__,
        "records": stats.pairs,
        "bytes": len(payload),
        "sha256": hashlib.sha256(payload).hexdigest(),
        "sequence": job.sequence,
        "first": job.first,
        "last": job.last,
        "stats": stats.to_dict(),
    } | ({"start_pose": start_pose} if start_pose is not None else {})


def is_finished(entry: dict | None, path: Path, digest: str) -> bool:
    """Whether the shard at path is done: its manifest entry lists this config and code, and the file has
    the listed size and content digest (a shard corrupted in place is remade).

    An entry written before digests were recorded counts when every CRC of its shard holds (the caller
    then adds the file's digest to it).
    """
    if entry is None or entry.get("config_hash") != digest or entry.get("code_version") != __version__:
        return False
    if manifest_problems(path, entry):
        return False
    return "sha256" in entry or not verify_shard(path, expected_records=entry.get("records"))
