"""The units of work of a labelling run: a shard to make, a piece of it to label, and what a labelled
piece hands back to the driver (which alone writes files)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from labelgen import __version__
from labelgen.config import RunConfig
from labelgen.report.flow_truth import FlowScore
from labelgen.run.records import ShardStats
from labelgen.shards import PairLabel, ShardInfo


@dataclass(frozen=True)
class ShardJob:
    """One shard to make: pairs (k-1, k) for first <= k <= last of one sequence, written at path."""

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
    """Cut pairs 1..n_frames-1 into shards of cfg.shard_size pairs, files of cfg.format in out.

    sequence is the key the reader opens ('.' for a folder that is itself the sequence); files are
    named after `name`, the reader's sequence name.
    """
    stem = name or sequence
    jobs = []
    for first in range(1, n_frames, cfg.shard_size):
        last = min(first + cfg.shard_size - 1, n_frames - 1)
        path = out / f"{stem}_{first:06d}-{last:06d}.{cfg.format}"
        jobs.append(ShardJob(dataset, str(root), sequence, reader_options, first, last, path))
    return jobs


@dataclass(frozen=True, eq=False)
class PieceJob:
    """Pairs first..last of one shard: the whole shard, or a pair range of it that the run's driver
    assembles with the others in order (labelgen.run.pieces).

    The labelling starts warmup pairs before first, from the motion state previous_T (the accepted
    motion before that pair, None as at the shard's first pair): warm-up pairs make no records, they
    only bring the chain of accepted motions up to first. redo: a range labelled again from the
    shard's exact state (its pairs were counted by the progress report already).
    """

    shard: ShardJob
    first: int
    last: int
    warmup: int = 0
    previous_T: np.ndarray | None = None
    redo: bool = False

    @property
    def pairs(self) -> int:
        return self.last - self.first + 1

    @property
    def whole_shard(self) -> bool:
        """Labelled exactly as the shard itself: from its first pair, without a state, to its last."""
        shard = self.shard
        return self.previous_T is None and (self.first, self.last, self.warmup) == (shard.first, shard.last, 0)


@dataclass(eq=False)
class PieceResult:
    """What a labelled piece hands back to the driver (which alone writes files).

    start_state: the accepted motion (4, 4) before pair first as this piece's own chain reached it
    (None: none); end_state and state_before_last: the same after its last pair and before it, so
    that the driver carries the shard's state on without chaining it again. A whole shard comes back
    encoded: payload holds the shard's bytes (from info.start_pose, the origin where that is None) and
    stats its figures; any other piece brings its records, their (flow EPE, FlowScore) against
    synthetic truth ((None, None) without it) and the shard metadata of its range, and with MCAP their
    chunks compressed already (shards.pre_encode), so that the driver only places them. steps:
    T_prev_cur (4, 4) of its records, for the driver's chain of start poses. code_version: the
    labelgen version of the process that labelled it. seconds: per record, the seconds of each stage
    of its pair (labelgen.run.label.pair_seconds), with the piece's encoding shared out over its records.
    """

    piece: PieceJob
    start_state: np.ndarray | None
    info: ShardInfo
    records: list[PairLabel] = field(default_factory=list)
    truth: list[tuple[float | None, FlowScore | None]] = field(default_factory=list)
    payload: bytes | None = None
    stats: ShardStats | None = None
    steps: list[np.ndarray] = field(default_factory=list)
    chunks: list | None = None
    code_version: str = __version__
    seconds: list[dict[str, float]] = field(default_factory=list)
    end_state: np.ndarray | None = None
    state_before_last: np.ndarray | None = None
