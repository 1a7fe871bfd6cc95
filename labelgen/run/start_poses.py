"""The start poses of a sequence's shards (ShardInfo.start_pose, the Foxglove /tf), so that the shards of
a sequence share one world frame.

A worker knows a shard's start pose from ground truth, or at the sequence's first frame
(:func:`start_pose`); for the other shards it is the label chain over every earlier pair, the end pose of
the shard before, which only the driver sees in order (:class:`StartPoses`). A shard whose predecessor is
unfinished is written at once from the origin and listed as pending (manifest start_pose PENDING), so
that no labelled shard waits in memory and an interrupted run loses nothing; once its predecessor's end is
known the driver restarts it (labelgen.shards.restart_shard: metadata, /tf and the trails only), in this run
or the next.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np

from labelgen.core.geometry import relative_pose
from labelgen.errors import LabelgenError
from labelgen.readers.base import StereoFrame
from labelgen.run.jobs import ShardJob
from labelgen.shards import ShardInfo, read_info, restart_shard
from labelgen.shards.api import end_pose, label_steps

PENDING = "pending"  # a manifest entry's start_pose: written from the origin, its start pose yet to come


def start_pose(reader, frame: StereoFrame) -> tuple[list | None, str | None]:
    """(ShardInfo.start_pose, start_pose_source) of a shard whose first frame is this loaded one: its
    ground-truth pose in the camera frame of the sequence's frame 0; without ground truth of either frame
    the identity for frame 0 itself (its pose by definition, chained from no label) and (None, None) for
    any other frame (the driver chains the labels before it, :class:`StartPoses`)."""
    origin = frame.T_world_cam if frame.index == 0 else reader[0].T_world_cam
    if frame.T_world_cam is not None and origin is not None:
        return relative_pose(origin, frame.T_world_cam).tolist(), "ground_truth"
    return (np.eye(4).tolist(), "labels") if frame.index == 0 else (None, None)


class StartPoses:
    """The start poses of the shards of each sequence, in the driver.

    Keeps the end pose of every shard (labelgen.shards.api.end_pose from its own start pose over its
    T_prev_cur): of shards written in this run, and read back (start_pose and records) from shards an
    earlier run finished; and which shards are pending.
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
            self._ends[job.name] = end_pose(start, steps)

    def pending_after(self, job: ShardJob) -> Iterator[ShardJob]:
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


def started(info: ShardInfo, start: list) -> ShardInfo:
    """info with start as its start pose, chained from the labels, where it has none of its own."""
    return info if info.start_pose is not None else replace(info, start_pose=start, start_pose_source="labels")


def restarted(shard: bytes | Path, fmt: str, start: list) -> tuple[bytes, list]:
    """The shard (its bytes or file) given the start pose start, and its records' T_prev_cur."""
    try:
        return restart_shard(shard, fmt, start, "labels")
    except ValueError as exc:
        raise LabelgenError(
            f"cannot give the shard its start pose: {exc}", shard if isinstance(shard, Path) else None
        ) from None
