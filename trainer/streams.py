"""Training with the state carried over (DataConfig.carry_state): batches of parallel streams.

Evaluation runs a model over a whole sequence with its LSTM state and bias
state S carried from pair to pair. Training on independent windows that all
start from zero state teaches the model a regime it never meets at evaluation
(the state grows far beyond anything seen in training). Here every batch slot
is a *stream*: it walks one training sequence window after window, from a
random start pair (so window boundaries move), and the trainer hands each
stream's state, detached, from one batch to the next (truncated
backpropagation through time at the window length). A stream ends after
``stream_windows`` windows, at the end of its sequence, or at a pair it may
not use (a validation block, a missing pair); the next one starts elsewhere
with zero state, which the batch says with ``reset``.

Each batch is the dict of :func:`trainer.data.window_tensors`, stacked over
the B slots, plus ``stream``: [B] int64 ids and ``reset``: [B] bool.
"""

from __future__ import annotations

import bisect
import random
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from torch.utils.data import IterableDataset, get_worker_info

from labelgen.shards import PairLabel, iter_records, read_info
from trainer.data import Augmentation, DataConfig, draw_augmentation, is_validation, window_tensors
from trainer.errors import DataError

MAX_STARTS = 1000  # random starts in a row that found no window: the data cannot feed a stream


@dataclass(frozen=True)
class SequenceShards:
    """One sequence's shards in order, with the index_cur of each shard's first pair and its pair count."""

    name: str
    shards: tuple[Path, ...]
    firsts: tuple[int, ...]
    pairs: int


def sequences_of(shards: Sequence[Path]) -> list[SequenceShards]:
    """Group shards by (dataset, sequence), each in pair order."""
    groups: dict[tuple[str, str], list] = {}
    for path in shards:
        info = read_info(path)
        groups.setdefault((info.dataset, info.sequence), []).append((info.first, info.records, Path(path)))
    out = []
    for (_, name), items in sorted(groups.items()):
        items.sort()
        out.append(
            SequenceShards(
                name, tuple(p for _, _, p in items), tuple(f for f, _, _ in items), sum(n for _, n, _ in items)
            )
        )
    return out


class Stream:
    """Consecutive training windows of one sequence from a start pair; ``next_window`` -> list or None (ended)."""

    def __init__(self, seq: SequenceShards, start: int, config: DataConfig, augment: Augmentation, limit: int):
        self.config, self.augment, self.left = config, augment, limit
        k = max(0, bisect.bisect_right(seq.firsts, start) - 1)
        self._records = (r for path in seq.shards[k:] for r in iter_records(path) if r.index_cur >= start)
        self._last: int | None = None

    def next_window(self) -> list[PairLabel] | None:
        if self.left <= 0:
            return None
        window = []
        for r in self._records:
            joins = self._last is None or r.index_prev == self._last
            if not joins or is_validation(r.sequence, r.index_cur, self.config):
                return None  # a gap or a held-out pair ends the stream
            window.append(r)
            self._last = r.index_cur
            if len(window) == self.config.window:
                self.left -= 1
                return window
        return None


class StreamBatches(IterableDataset):
    """Endless batches of ``batch_size`` streams over the training pairs of the shards (module docstring).

    Seeded per (seed, rank, worker); ``skip_batches`` resumes after that many batches of this rank's
    DataLoader (batch_size=None), reproducing the stream exactly, as ShardWindows does.
    """

    def __init__(
        self,
        shards: Sequence[Path],
        config: DataConfig,
        size: tuple[int, int],
        batch_size: int,
        seed: int = 0,
        rank: int = 0,
        world: int = 1,
        skip_batches: int = 0,
    ) -> None:
        self.sequences = sequences_of(shards)
        self.config, self.size, self.batch_size = config, size, batch_size
        self.seed, self.rank, self.world, self.skip_batches = seed, rank, world, skip_batches

    def __iter__(self) -> Iterator[dict]:
        info = get_worker_info()
        workers, worker = (1, 0) if info is None else (info.num_workers, info.id)
        worker = (worker + self.skip_batches) % workers  # as ShardWindows: workers take over each other's streams
        skip = -(-(self.skip_batches - worker) // workers) if self.skip_batches > worker else 0
        rng = random.Random(f"{self.seed}:streams:{self.rank}:{worker}")
        first_id = (self.rank * workers + worker) * self.batch_size
        streams = [self._start(rng) for _ in range(self.batch_size)]
        while True:
            windows, resets = [], []
            for b in range(self.batch_size):
                window, reset, tries = streams[b].next_window(), False, 0
                while window is None:
                    tries += 1
                    if tries > MAX_STARTS:
                        raise DataError(
                            f"no stream of {self.config.window} consecutive training pairs could be started in "
                            f"{MAX_STARTS} tries: the sequences are shorter than a window or held out for validation"
                        )
                    streams[b], reset = self._start(rng), True
                    window = streams[b].next_window()
                windows.append((window, streams[b].augment))
                resets.append(reset)
            if skip:
                skip -= 1
                continue
            yield self._batch(windows, resets, first_id)

    def _start(self, rng: random.Random) -> Stream:
        """A new stream: a sequence drawn by its pair count, a random start pair, one augmentation."""
        seq = rng.choices(self.sequences, weights=[s.pairs for s in self.sequences])[0]
        first = seq.firsts[0]
        span = max(1, seq.pairs - self.config.window)
        augment = draw_augmentation(self.config, rng)
        return Stream(seq, first + rng.randrange(span), self.config, augment, self.config.stream_windows)

    def _batch(self, windows, resets, first_id: int) -> dict:
        items = [window_tensors(w, self.config, self.size, a) for w, a in windows]
        out = {k: torch.stack([it[k] for it in items]) for k in items[0] if k != "sequence"}
        out["stream"] = torch.arange(first_id, first_id + len(items), dtype=torch.int64)
        out["reset"] = torch.tensor(resets, dtype=torch.bool)
        return out


class StreamState:
    """The carried state of every stream: id -> (h [layers x hidden], c [layers x hidden], S [6])."""

    def __init__(self) -> None:
        self.states: dict[int, tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = {}

    def take(self, batch: dict, device: torch.device):
        """(bias [B x 6] or None, hidden (h, c) [layers x B x hidden] or None) for the batch's streams;
        zeros for streams that restart or were never seen. None, None when every stream starts afresh."""
        ids, reset = batch["stream"].tolist(), batch["reset"].tolist()
        known = [self.states.get(i) if not r else None for i, r in zip(ids, reset, strict=True)]
        if all(k is None for k in known):
            return None, None
        template = next(k for k in known if k is not None)
        h, c, S = (
            torch.stack(
                [(k[j] if k is not None else torch.zeros_like(template[j])) for k in known], dim=-2 if j < 2 else 0
            )
            for j in range(3)
        )
        return S.to(device), (h.to(device), c.to(device))

    def put(self, batch: dict, out: dict) -> None:
        """Keep the streams' state after this batch (detached, on the CPU)."""
        if out.get("hidden") is None:
            return
        h, c = (x.detach().float().cpu() for x in out["hidden"])  # [layers x B x hidden]
        S = out["next_bias"].detach().float().cpu()  # [B x 6]
        for b, i in enumerate(batch["stream"].tolist()):
            self.states[i] = (h[:, b].clone(), c[:, b].clone(), S[b].clone())

    def to_dict(self) -> dict:
        """Tensors only (checkpoints load with weights_only)."""
        return {str(i): {"h": h, "c": c, "S": S} for i, (h, c, S) in self.states.items()}

    @classmethod
    def from_dict(cls, data: dict) -> StreamState:
        state = cls()
        state.states = {int(i): (v["h"], v["c"], v["S"]) for i, v in data.items()}
        return state
