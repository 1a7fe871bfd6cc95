"""What the driver does with the shards of a run: skip the finished ones, and write each labelled shard
as it comes, with its start pose where that is known (labelgen.run.start_poses), restarting the pending
shards after it once it is."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

from labelgen.config import RunConfig, config_hash
from labelgen.run.jobs import PieceResult, ShardJob
from labelgen.run.label import share_out
from labelgen.run.output import OutputFolder, is_finished, manifest_entry
from labelgen.run.records import ShardStats
from labelgen.run.start_poses import PENDING, StartPoses, restarted, started
from labelgen.shards import ShardInfo, encode_shard
from labelgen.shards.manifest import file_digest

if TYPE_CHECKING:
    from labelgen.run.driver import RunProgress


class ShardWriter:
    """The shards of a run in its output folder: on creation, which are finished (stats, skipped) and
    which are to make (todo); then :meth:`write` for each labelled one. stats ends up holding the figures
    of every shard of the run."""

    def __init__(self, folder: OutputFolder, jobs: list[ShardJob], cfg: RunConfig, progress: RunProgress):
        self._folder, self._cfg, self._progress = folder, cfg, progress
        self._digest = config_hash(cfg)
        self._manifest = folder.manifest()
        folder.remove_temporary_files()
        self._starts = StartPoses(jobs)
        self.stats: dict[str, ShardStats] = {}
        self.todo: list[ShardJob] = []
        shards = self._manifest["shards"]
        for job in jobs:
            entry = shards.get(job.name)
            if is_finished(entry, job.path, self._digest):
                if "sha256" not in entry:  # written before digests were recorded: adopted with its digest
                    shards[job.name] = entry = entry | {"sha256": file_digest(job.path)}
                self.stats[job.name] = ShardStats.from_dict(entry["stats"])
                progress.skipped.append(job.name)
                progress.on_pairs(job.last - job.first + 1)
                self._starts.finished_before(job, pending=entry.get("start_pose") == PENDING)
            else:
                shards.pop(job.name, None)
                self.todo.append(job)
        folder.save_manifest(self._manifest)

    def restart_pending(self) -> None:
        """Give their start poses to the pending shards of an earlier run whose predecessor is on disk."""
        for job in self._starts.restartable():
            self._give_starts(self._starts.before(job))

    def write(self, job: ShardJob, result: PieceResult) -> None:
        """Write a labelled shard: encoded by its worker, or placed here from its pieces' chunks."""
        began = time.perf_counter()
        info, payload = result.info, result.payload
        start = self._start_of(job, info)
        if info.start_pose is None and start is not None:
            if payload is None:
                info = started(info, start)
            else:
                payload, _ = restarted(payload, self._cfg.format, start)
        if payload is None:
            payload = encode_shard(result.records, info, self._cfg.format, self._cfg.image_codec, result.chunks)
        self._write(job, payload, result.stats, pending=start is None)
        self._progress.pair_seconds.extend(share_out(result.seconds, "shard", time.perf_counter() - began))
        self._starts.written(job, start, result.steps)
        if start is not None:
            self._give_starts(job)

    def _write(self, job: ShardJob, payload: bytes, stats: ShardStats, pending: bool) -> None:
        entry = manifest_entry(job, payload, stats, self._digest, PENDING if pending else None)
        self._folder.write_shard(self._manifest, job, payload, entry)
        self.stats[job.name] = stats

    def _start_of(self, job: ShardJob, info: ShardInfo) -> list | None:
        """job's start pose: the one its first piece knows, else the end of the shard before (None: unknown)."""
        return info.start_pose if info.start_pose is not None else self._starts.start(job)

    def _give_starts(self, job: ShardJob) -> None:
        """job's end pose is known: restart the pending shards after it, in order."""
        for after in self._starts.pending_after(job):
            start = self._starts.start(after)
            payload, steps = restarted(after.path, self._cfg.format, start)
            stats = ShardStats.from_dict(self._manifest["shards"][after.name]["stats"])
            self._write(after, payload, stats, pending=False)
            self._starts.written(after, start, steps)
