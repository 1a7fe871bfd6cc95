"""Where pieces are labelled on this machine: in this process, or in local worker processes (on a
cluster: labelgen.run.ray_pool). Each pool takes pieces with submit() and hands results back as they
finish with finished(); release() says that no piece will come any more (every one handed out is back),
so the pool may let its workers go before the block ends. None of them writes a file (the run's driver
does).

Every labelling process runs open3d and OpenCV on one thread: the results are then bit-reproducible,
whichever process labels a piece.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import pickle
import queue
import shutil
import signal
import socket
import sys
import tempfile
import threading
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

from labelgen.config import RunConfig
from labelgen.errors import LabelgenError
from labelgen.run.jobs import PieceJob, PieceResult
from labelgen.run.label import label_piece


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

    def release(self) -> None:
        pass

    def submit(self, piece: PieceJob) -> None:
        self._todo.append(piece)

    def finished(self) -> list[PieceResult]:
        if not self._todo:
            return []
        piece = self._todo.pop(0)
        return [label_piece(piece, self._cfg, tick=lambda: self._on_pairs(1))]


_TICKS: mp.Queue | None = None
_HANDOVER: str | None = None  # the folder a worker leaves its results in (ProcessPool)

START_METHODS = ("fork", "spawn", "forkserver")


def start_method() -> str:
    """How local labelling processes start: LABELGEN_START_METHOD when set, else 'fork' on Linux
    (a new process begins labelling at once, where a spawned one first spends seconds importing
    open3d, OpenCV and scipy) and 'spawn' elsewhere (fork is unsafe on macOS).

    Forking is safe here because the pool starts its processes before this process labels anything
    (ProcessPoolExecutor launches every forked worker on the first submit) and every labelling
    process runs OpenCV and open3d on one thread."""
    method = os.environ.get("LABELGEN_START_METHOD") or ("fork" if sys.platform == "linux" else "spawn")
    if method not in START_METHODS or method not in mp.get_all_start_methods():
        valid = [m for m in START_METHODS if m in mp.get_all_start_methods()]
        raise LabelgenError(f"LABELGEN_START_METHOD={method!r}: expected one of {', '.join(valid)}")
    return method


HANDOVER_PREFIX = "labelgen-pieces-"


def handover_folder() -> str:
    """A new folder in the temporary folder for the workers' results, named after this machine and
    process: labelgen-pieces-HOST-PID-*. Folders of this user that runs on this machine left when they
    were killed (their process is gone) are removed first, with whatever pieces they held."""
    host = socket.gethostname().replace("-", "_")
    tmp = Path(tempfile.gettempdir())
    for old in tmp.glob(f"{HANDOVER_PREFIX}{host}-*-*"):
        pid = old.name[len(HANDOVER_PREFIX) + len(host) + 1 :].split("-")[0]
        try:
            left = pid.isdigit() and old.is_dir() and old.stat().st_uid == os.getuid() and not _alive(int(pid))
        except OSError:  # removed meanwhile by another run
            continue
        if left:
            shutil.rmtree(old, ignore_errors=True)
    try:
        return tempfile.mkdtemp(prefix=f"{HANDOVER_PREFIX}{host}-{os.getpid()}-")
    except OSError as exc:
        raise LabelgenError(
            f"cannot make a folder for the workers' labels in the temporary folder {tmp} ({exc.strerror}); "
            "set TMPDIR to a writable folder"
        ) from None


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's
        pass
    return True


PR_SET_PDEATHSIG = 1  # prctl(2) option: the signal this process gets when its parent thread ends


def end_with_parent(parent: int) -> None:
    """Make this worker end when the run's process (PID parent) does, even when that one is SIGKILLed and
    cannot stop its pool: on Linux the kernel sends SIGKILL (prctl PR_SET_PDEATHSIG); a parent gone
    already (before the prctl, or on a system without it) ends the worker here, as between pieces
    (_label_in_worker)."""
    if sys.platform == "linux":
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    _exit_if_orphaned(parent)


def _exit_if_orphaned(parent: int | None) -> None:
    """End this worker at once when its parent (PID; None: not started as a worker) is gone: it was then
    handed to another process."""
    if parent is not None and os.getppid() != parent:
        os._exit(1)


_PARENT: int | None = None  # PID of the run that started this worker


def _init_worker(ticks: mp.Queue, handover: str, parent: int) -> None:
    global _TICKS, _HANDOVER, _PARENT
    _TICKS, _HANDOVER, _PARENT = ticks, handover, parent
    end_with_parent(parent)
    set_threads(1)


def _label_in_worker(piece: PieceJob, cfg: RunConfig) -> str:
    """Label the piece and leave the result in a file of the handover folder: its path.

    A piece's records and compressed chunks are tens of MB, which reach the driver several times
    faster through a file (pickle protocol 5, the page cache) than through the executor's pipe. A run
    killed outright leaves the folder behind, and the next run on the machine removes it
    (handover_folder)."""
    _exit_if_orphaned(_PARENT)
    result = label_piece(piece, cfg, tick=lambda: _TICKS.put(1))
    path = None
    try:
        fd, path = tempfile.mkstemp(suffix=".pickle", dir=_HANDOVER)
        with os.fdopen(fd, "wb") as f:
            pickle.dump(result, f, protocol=5)
    except BaseException as exc:
        if path is not None:
            os.unlink(path)
        if isinstance(exc, OSError):  # a full or vanished temporary folder
            where = f"{piece.shard.name} over through {_HANDOVER}"
            raise LabelgenError(f"cannot hand the labels of {where}: {exc}") from None
        raise
    return path


def _taken_over(path: str) -> PieceResult:
    """The result a worker left at path (removed once read)."""
    try:
        with open(path, "rb") as f:
            return pickle.load(f)
    finally:
        os.unlink(path)


class ProcessPool:
    """workers labelling processes: this one, on a thread beside the dispatching one, and workers - 1
    local ones (forked on Linux, see start_method).

    This process labels too, so that none of the N cores waits while a new process imports its
    libraries (seconds). Pieces are handed out one per worker as workers come free.
    """

    def __init__(self, workers: int, cfg: RunConfig, on_pairs: Callable[[int], None]):
        assert workers >= 2
        self.workers = workers
        self._cfg, self._on_pairs = cfg, on_pairs
        self._todo: list[PieceJob] = []
        self._remote: set[Future] = set()
        self._local: Future | None = None

    def __enter__(self) -> ProcessPool:
        ctx = mp.get_context(start_method())
        self._ticks = ctx.Queue()
        self._local_ticks: queue.SimpleQueue = queue.SimpleQueue()
        self._handover = handover_folder()  # TMPDIR, this machine's only
        self._executor = ProcessPoolExecutor(
            self.workers - 1,
            mp_context=ctx,
            initializer=_init_worker,
            initargs=(self._ticks, self._handover, os.getpid()),
        )
        set_threads(1)
        return self

    def __exit__(self, *exc) -> None:
        self._todo.clear()
        self._executor.shutdown(wait=True, cancel_futures=True)
        shutil.rmtree(self._handover, ignore_errors=True)
        self._drain()

    def release(self) -> None:
        pass  # the workers end in __exit__ at once: nothing to gain by ending them earlier

    def submit(self, piece: PieceJob) -> None:
        self._todo.append(piece)
        self._dispatch()

    def finished(self, timeout: float = 0.2) -> list[PieceResult]:
        running = self._remote | ({self._local} if self._local is not None else set())
        done, _ = wait(running, timeout=timeout, return_when=FIRST_COMPLETED)
        self._remote -= done
        if self._local in done:
            self._local = None
        self._drain()
        try:
            results = [future.result() for future in done]
            results = [_taken_over(r) if isinstance(r, str) else r for r in results]
        except BrokenProcessPool:
            raise LabelgenError(
                "a labelling worker process died (killed, or out of memory); the finished shards are kept, "
                "a rerun makes the others"
            ) from None
        self._dispatch()
        return results

    def _dispatch(self) -> None:
        while self._todo and len(self._remote) < self.workers - 1:
            self._remote.add(self._executor.submit(_label_in_worker, self._todo.pop(0), self._cfg))
        if self._todo and self._local is None:
            self._local = self._label_here(self._todo.pop(0))

    def _label_here(self, piece: PieceJob) -> Future:
        """Label piece on a daemon thread of this process (an interrupted run need not wait for it)."""
        future: Future = Future()

        def tick() -> None:
            self._local_ticks.put(1)

        def run() -> None:
            try:
                set_threads(1)  # OpenMP's thread count is per thread: this one's too
                future.set_result(label_piece(piece, self._cfg, tick=tick))
            except BaseException as exc:  # handed to the dispatching thread, which raises it
                future.set_exception(exc)

        threading.Thread(target=run, name=f"labelgen {piece.shard.name}", daemon=True).start()
        return future

    def _drain(self) -> None:
        n = 0
        for ticks in (self._ticks, self._local_ticks):
            while True:
                try:
                    n += ticks.get_nowait()
                except queue.Empty:
                    break
        if n:
            self._on_pairs(n)
