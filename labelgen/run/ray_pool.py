"""Label pieces as tasks on a Ray cluster (``pip install 'deepvio[ray]'``).

Each task opens the dataset at the path the driver gives it, so every node must
see the dataset at that same path (a shared or copied folder). A task returns
the finished shard's bytes (or a piece's records) and stats; only the driver
writes into the output folder. Ray retries a task whose worker or node dies, up
to RETRIES times; an error of labelgen's own (a corrupt image, say) is not
retried but reported as in a local run. Every task runs open3d and OpenCV on
one thread and asks Ray for one CPU, so a node runs as many tasks as it has CPUs.
"""

from __future__ import annotations

import logging
import socket
import threading
from collections.abc import Callable

from labelgen import __version__
from labelgen.config import RunConfig
from labelgen.errors import LabelgenError
from labelgen.run.jobs import PieceJob, PieceResult
from labelgen.run.label import label_piece
from labelgen.run.local_pool import set_threads

RETRIES = 3  # Ray's retries of a task whose worker process or node died
CONNECT_TIMEOUT_S = 10.0  # how long the head's port may take to answer before the run gives up


def _label_task(piece: PieceJob, cfg: RunConfig) -> PieceResult:
    set_threads(1)
    return label_piece(piece, cfg)


def import_ray():
    """The ray module; LabelgenError saying how to install it when it is missing."""
    try:
        import ray
    except ImportError:
        raise LabelgenError(
            "--ray needs the ray package, which is not installed; install it with pip install 'deepvio[ray]' "
            "(or pip install ray), on every node of the cluster"
        ) from None
    return ray


def check_address(address: str) -> None:
    """LabelgenError when address is neither 'auto' nor HOST:PORT with a port number (checked before a run
    touches its output folder; whether a cluster answers there, connect finds out)."""
    host, sep, port = address.rpartition(":")
    if address == "auto" or (sep and host.strip() and " " not in host and port.isdigit() and 0 < int(port) < 65536):
        return
    raise LabelgenError(
        f"--ray '{address}': expected 'auto' or the address of the cluster's head as HOST:PORT, e.g. 10.0.0.5:6379"
    )


def connect(ray, address: str) -> None:
    """Attach this process to the running cluster at address ('auto': the one this machine is part of).

    LabelgenError when no cluster is found or its head does not answer within CONNECT_TIMEOUT_S.
    """
    host_port = _bootstrap_address(address)
    if host_port is not None:
        host, _, port = host_port.rpartition(":")
        try:
            socket.create_connection((host, int(port)), timeout=CONNECT_TIMEOUT_S).close()
        except (OSError, ValueError) as exc:
            raise LabelgenError(
                f"no Ray cluster answers at {host_port} ({getattr(exc, 'strerror', None) or exc}); start its head "
                "with `ray start --head` or give the head's HOST:PORT to --ray"
            ) from None
    try:
        ray.init(address=address, logging_level=logging.WARNING, log_to_driver=False)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        raise LabelgenError(f"cannot attach to the Ray cluster at '{address}': {exc}") from None


def _bootstrap_address(address: str) -> str | None:
    """HOST:PORT of the cluster's head for address ('auto' is looked up the way Ray does); None when this
    Ray version cannot tell (then ray.init finds out)."""
    try:
        from ray._private.services import canonicalize_bootstrap_address_or_die
    except ImportError:
        return None if address == "auto" else address
    try:
        return canonicalize_bootstrap_address_or_die(address)
    except ConnectionError as exc:
        raise LabelgenError(f"no Ray cluster to run on (--ray {address}): {exc}") from None
    except ValueError as exc:  # an address Ray cannot parse
        raise LabelgenError(f"--ray '{address}': {exc}; expected 'auto' or the head's HOST:PORT") from None


class RayPool:
    """The shard jobs as Ray tasks, one CPU each; workers is the cluster's CPU count."""

    def __init__(self, address: str, cfg: RunConfig, on_pairs: Callable[[int], None]):
        self._address, self._cfg, self._on_pairs = address, cfg, on_pairs
        self._pending: dict = {}  # ObjectRef -> PieceJob
        self._leaving: threading.Thread | None = None  # detaching from the cluster (release)

    def __enter__(self) -> RayPool:
        self._ray = ray = import_ray()
        connect(ray, self._address)
        self.workers = max(1, int(ray.cluster_resources().get("CPU", 1)))
        self._task = ray.remote(num_cpus=1, max_retries=RETRIES)(_label_task)
        self._cfg_ref = ray.put(self._cfg)
        return self

    def __exit__(self, *exc) -> None:
        if self._leaving is None:
            for ref in self._pending:
                self._ray.cancel(ref, force=True)
            self._ray.shutdown()
        else:
            self._leaving.join()

    def release(self) -> None:
        """Detach from the cluster on a thread of its own, while the driver writes the last shards: ray's
        shutdown waits a fraction of a second, mostly idle, which would otherwise come after them."""
        assert not self._pending
        if self._leaving is None:
            self._leaving = threading.Thread(target=self._ray.shutdown, name="labelgen ray shutdown", daemon=True)
            self._leaving.start()

    def submit(self, piece: PieceJob) -> None:
        self._pending[self._task.remote(piece, self._cfg_ref)] = piece

    def finished(self, timeout: float = 0.2) -> list[PieceResult]:
        ready, _ = self._ray.wait(list(self._pending), num_returns=1, timeout=timeout)
        results = []
        for ref in ready:
            piece = self._pending.pop(ref)
            result = self._get(ref, piece)
            if result.code_version != __version__:
                raise LabelgenError(
                    f"a Ray worker runs labelgen {result.code_version}, this driver {__version__}; install the "
                    "same version on every node"
                )
            if not piece.redo:
                self._on_pairs(piece.pairs)
            results.append(result)
        return results

    def _get(self, ref, piece: PieceJob) -> PieceResult:
        ray = self._ray
        try:
            return ray.get(ref)
        except ray.exceptions.RayTaskError as exc:
            if isinstance(exc.cause, LabelgenError):
                raise exc.cause from None
            raise LabelgenError(f"labelling {_name(piece)} failed on the cluster: {exc.cause!r}") from None
        except ray.exceptions.RayError as exc:  # a worker or node died more often than the retries allow
            why = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise LabelgenError(f"labelling {_name(piece)} failed on the cluster ({RETRIES} retries): {why}") from None


def _name(piece: PieceJob) -> str:
    return f"{piece.shard.name} pairs {piece.first}-{piece.last}"
