"""Work below the shard: cut shards into pair ranges (pieces) that keep every worker busy, and
assemble a shard from its pieces in order, byte-identical to labelling it in one go (:func:`assemble`).

A shard's pairs depend on what came before them through the accepted motion
(labelgen.pipeline.accepted_motion), which seeds each pair's guess and jump
check, and through the pair before them, whose registration the three-frame
mask uses (the same state decides it). A piece that starts inside a shard cannot know that state before
the pieces ahead of it are done, so it labels WARMUP_PAIRS pairs before its
range from no state, and reports the state it reached. The driver, walking the
shard's pieces in order, knows the true state: when the two are equal (bit for
bit), every pair of the piece is what one pass over the shard would give, as
the labelling is deterministic with one thread; when they differ (a warm-up
pair rejected by the gate, or PnP failed on it), the piece is labelled again
with one warm-up pair from that pair's true state. Either way the shard's records are those of one pass.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass, field, replace

import numpy as np

from labelgen.run.jobs import PieceJob, PieceResult, ShardJob
from labelgen.run.records import shard_stats
from labelgen.shards.api import CHUNK_PAIRS

log = logging.getLogger(__name__)

WARMUP_PAIRS = 1  # pairs a piece labels before its range to reach the shard's motion state
PIECES_PER_WORKER = 2  # shards at most 1 / (this x workers) of the pairs keep the workers busy whole
MIN_PIECE_PAIRS = 10  # no piece shorter (a piece costs a warm-up pair and one frame's geometry more)


def plan_pieces(shards: list[ShardJob], workers: int) -> list[PieceJob]:
    """The pieces of the shards to make, longest first (the order to hand them out in).

    With one worker, or shards enough that each is at most 1 / (PIECES_PER_WORKER x workers) of the
    pairs, every shard is one piece. Otherwise the run's pairs, laid end to end in shard order, are cut
    at every multiple of 1 / workers of them, so that the workers can take equal shares with the fewest
    cuts (each costs a warm-up pair), each cut moved to the nearest chunk of its shard (CHUNK_PAIRS pairs
    from the shard's first, so that each piece compresses its own chunks): one shard of 40 pairs for 2
    workers gives 2 pieces of 20, three of 30 give 30, 16, 14 and 30. No piece is shorter than
    MIN_PIECE_PAIRS: fewer shares are cut where workers ones would be (each piece's warm-up and first
    frame cost more than its parallel share gains).
    """
    sizes = [job.last - job.first + 1 for job in shards]
    total = sum(sizes)
    whole = workers <= 1 or max(sizes, default=0) * PIECES_PER_WORKER * workers <= total
    shares = max(1, min(workers, total // MIN_PIECE_PAIRS))  # fewer, equal shares where pieces would be short
    cuts = [] if whole else [round(k * total / shares) for k in range(1, shares)]
    pieces, offset = [], 0
    for job, n in zip(shards, sizes, strict=True):
        starts = [0]
        for cut in (round((c - offset) / CHUNK_PAIRS) * CHUNK_PAIRS for c in cuts if offset < c < offset + n):
            if cut - starts[-1] >= MIN_PIECE_PAIRS and n - cut >= MIN_PIECE_PAIRS:
                starts.append(cut)
        for first, end in zip(starts, [*starts[1:], n], strict=True):
            begin = job.first + first
            pieces.append(PieceJob(job, begin, job.first + end - 1, warmup=min(WARMUP_PAIRS, begin - job.first)))
        offset += n
    return sorted(pieces, key=lambda p: -p.pairs)


def same_state(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    """Whether two motion states are the same, bit for bit (both None: no motion yet)."""
    if a is None or b is None:
        return a is None and b is None
    return bool(np.array_equal(a, b))


@dataclass
class ShardAssembly:
    """The pieces of one shard, checked in pair order as they come back.

    add() takes a piece's result and returns the pieces to label again; done is set once every piece
    of the shard has been accepted, and then result() gives what the driver writes. The shard's motion
    state is carried on from the accepted pieces' own chains (PieceResult.end_state), which started
    from it bit for bit.
    """

    shard: ShardJob
    pieces: list[PieceJob]
    _results: dict[int, PieceResult] = field(default_factory=dict)
    _accepted: list[PieceResult] = field(default_factory=list)
    _state: np.ndarray | None = None  # the shard's motion state after the accepted pieces
    _state_before_last: np.ndarray | None = None  # ... and before their last pair

    @property
    def done(self) -> bool:
        return len(self._accepted) == len(self.pieces)

    def add(self, result: PieceResult) -> list[PieceJob]:
        self._results[result.piece.first] = result
        while not self.done:
            piece = self.pieces[len(self._accepted)]
            result = self._results.pop(piece.first, None)
            if result is None:
                return []
            if not same_state(result.start_state, self._state):
                log.debug(
                    "%s pairs %d-%d: the warm-up did not reach the shard's motion state; labelling them again from it",
                    self.shard.name, piece.first, piece.last,
                )  # fmt: skip
                # one warm-up pair from its exact state: the three-frame mask of the first pair needs
                # the pair before it as one pass registers it (labelgen.pipeline.label_sequence)
                redo = PieceJob(self.shard, piece.first, piece.last, 1, self._state_before_last, redo=True)
                return [redo]
            self._state, self._state_before_last = result.end_state, result.state_before_last
            self._accepted.append(result)
        return []

    def result(self) -> PieceResult:
        """The shard as one piece: encoded already when a worker labelled it whole, else its records (and
        with MCAP their chunks, compressed by the workers)."""
        assert self.done
        if len(self._accepted) == 1 and self._accepted[0].payload is not None:
            return self._accepted[0]
        records = [r for piece in self._accepted for r in piece.records]
        truth = [e for piece in self._accepted for e in piece.truth]
        info = replace(self._accepted[0].info, last=self.shard.last, records=len(records))
        whole = PieceJob(self.shard, self.shard.first, self.shard.last)
        steps = [T for piece in self._accepted for T in piece.steps]
        parts = [piece.chunks for piece in self._accepted]
        chunks = None if any(c is None for c in parts) else [c for part in parts for c in part]
        stats = shard_stats(*self._accepted)
        seconds = [s for piece in self._accepted for s in piece.seconds]
        return PieceResult(whole, None, info, records, truth, stats=stats, steps=steps, chunks=chunks, seconds=seconds)


def assemble(pool, pieces: list[PieceJob]) -> Iterator[tuple[ShardJob, PieceResult]]:
    """Label the pieces in the pool (entered) and yield each shard, (job, the shard as one piece), in the
    order the shards are complete. Once every piece is back and none is to be labelled again, the pool
    is told (pool.release()) before the last shards are yielded, so that it can let its workers go
    meanwhile."""
    shards: dict[str, list[PieceJob]] = {}
    for piece in pieces:
        shards.setdefault(piece.shard.name, []).append(piece)
    assemblies = {name: ShardAssembly(own[0].shard, sorted(own, key=lambda p: p.first)) for name, own in shards.items()}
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
            yield assembly.shard, assembly.result()
            waiting -= 1
