"""Where pieces are labelled: in this process, in local worker processes, or as Ray tasks
(labelgen.ray_workers). Each pool takes pieces with submit() and hands results back as they finish
with finished(); none of them writes a file (the run's driver does).

Every labelling process runs open3d and OpenCV on one thread: the results are then bit-reproducible,
whichever process labels a piece.
"""

from __future__ import annotations

import multiprocessing as mp
import queue
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool

from labelgen.config import RunConfig
from labelgen.errors import LabelgenError
from labelgen.shard_job import PieceJob, PieceResult, label_piece


def set_threads(threads: int) -> None:
    """Threads of open3d and OpenCV in this process."""
    import cv2
    import open3d as o3d

    o3d.utility.set_max_threads(threads)
    cv2.setNumThreads(threads)


class InlinePool:
    """Labels each piece in this process, one at a time, when finished() is called."""

    def __init__(self, cfg: RunConfig, on_pairs: Callable[[int], None]):
        self.workers = 1
        self._cfg, self._on_pairs, self._todo = cfg, on_pairs, []

    def __enter__(self) -> InlinePool:
        set_threads(1)
        return self

    def __exit__(self, *exc) -> None:
        self._todo.clear()

    def submit(self, piece: PieceJob) -> None:
        self._todo.append(piece)

    def finished(self) -> list[PieceResult]:
        if not self._todo:
            return []
        piece = self._todo.pop(0)
        return [label_piece(piece, self._cfg, tick=None if piece.redo else lambda: self._on_pairs(1))]


_TICKS: mp.Queue | None = None


def _init_worker(ticks: mp.Queue) -> None:
    global _TICKS
    _TICKS = ticks
    set_threads(1)


def _label_in_worker(piece: PieceJob, cfg: RunConfig) -> PieceResult:
    return label_piece(piece, cfg, tick=None if piece.redo else lambda: _TICKS.put(1))


class ProcessPool:
    """workers local processes (spawned, so nothing of the driver's state leaks into them)."""

    def __init__(self, workers: int, cfg: RunConfig, on_pairs: Callable[[int], None]):
        self.workers = workers
        self._cfg, self._on_pairs = cfg, on_pairs
        self._pending: set[Future] = set()

    def __enter__(self) -> ProcessPool:
        ctx = mp.get_context("spawn")
        self._ticks = ctx.Queue()
        self._executor = ProcessPoolExecutor(
            self.workers, mp_context=ctx, initializer=_init_worker, initargs=(self._ticks,)
        )
        return self

    def __exit__(self, *exc) -> None:
        self._executor.shutdown(wait=True, cancel_futures=True)
        self._drain()

    def submit(self, piece: PieceJob) -> None:
        self._pending.add(self._executor.submit(_label_in_worker, piece, self._cfg))

    def finished(self, timeout: float = 0.2) -> list[PieceResult]:
        done, self._pending = wait(self._pending, timeout=timeout, return_when=FIRST_COMPLETED)
        self._drain()
        try:
            return [future.result() for future in done]
        except BrokenProcessPool:
            raise LabelgenError(
                "a labelling worker process died (killed, or out of memory); the finished shards are kept, "
                "a rerun makes the others"
            ) from None

    def _drain(self) -> None:
        n = 0
        while True:
            try:
                n += self._ticks.get_nowait()
            except queue.Empty:
                break
        if n:
            self._on_pairs(n)
