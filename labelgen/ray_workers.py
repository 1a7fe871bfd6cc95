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
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

from labelgen import __version__
from labelgen.config import RunConfig
from labelgen.errors import LabelgenError
from labelgen.shard_job import PieceJob, PieceResult, label_piece
from labelgen.workers import set_threads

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
        shutdown waits 0.25 s (on a 2-node local cluster, 0.006 s of it CPU), which would otherwise come
        after them."""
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


class LocalCluster:
    """A Ray cluster of ``ray start --block`` processes on this machine, one CPU per node, for trying
    --ray (tests and bench/throughput.py use it): ``with LocalCluster(2) as cluster: ... cluster.address``.

    The nodes run this Python's ray command, import the labelgen this process imports, share a fresh
    token (RAY_AUTH_TOKEN_PATH, also set in this process while the cluster runs), run their task
    workers at niceness 0 (Ray's default is 15) and keep their files in a temporary folder. Leaving
    the block stops every node (SIGTERM, then SIGKILL after 60 s).
    """

    def __init__(self, nodes: int = 2, timeout_s: float = 120.0):
        self.size, self.timeout_s = nodes, timeout_s
        self.nodes: list[subprocess.Popen] = []
        self.address = ""

    def __enter__(self) -> LocalCluster:
        ray = shutil.which("ray", path=str(Path(sys.executable).parent)) or shutil.which("ray")
        if ray is None:
            raise LabelgenError(f"no ray command beside {sys.executable} or on PATH; pip install 'deepvio[ray]'")
        self._tmp = Path(tempfile.mkdtemp(prefix="lgray-"))  # short: Ray's socket paths live below it
        token = self._tmp / "auth_token"
        token.write_text(secrets.token_hex(32))
        self._saved_token = os.environ.get("RAY_AUTH_TOKEN_PATH")
        os.environ["RAY_AUTH_TOKEN_PATH"] = str(token)
        checkout = str(Path(__file__).resolve().parents[1])  # the nodes' workers import this labelgen
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (checkout, os.environ.get("PYTHONPATH")) if p)}
        env |= {"OMP_NUM_THREADS": "1", "RAY_GRACEFUL_SHUTDOWN_DRAIN_TIMEOUT_S": "2"}
        # Ray runs task workers at niceness 15; on a machine shared with other work (and against -j N,
        # whose workers run at 0) that starves them, so the local cluster's workers run at 0
        env["RAY_worker_niceness"] = "0"
        common = ["--num-cpus", "1", "--node-ip-address", "127.0.0.1", "--object-store-memory", str(200 << 20)]
        port = _free_port()
        self.address = f"127.0.0.1:{port}"
        head = [*common, "--head", "--port", str(port), "--temp-dir", str(self._tmp / "t"), "--disable-usage-stats"]
        head += ["--include-dashboard", "false", "--dashboard-port", str(_free_port())]
        head += ["--ray-client-server-port", str(_free_port())]
        try:
            self._start([ray, "start", *head], env)
            for i in range(1, self.size):
                self._start([ray, "start", *common, "--address", self.address], env, f"node{i}")
        except BaseException:
            self.__exit__()
            raise
        return self

    def _start(self, command: list[str], env: dict, name: str = "head") -> None:
        log = self._tmp / f"{name}.log"
        with open(log, "wb") as f:
            self.nodes.append(
                subprocess.Popen(
                    [*command, "--block"], env=env, stdout=f, stderr=subprocess.STDOUT, start_new_session=True
                )
            )
        deadline = time.monotonic() + self.timeout_s
        while "Ray runtime started" not in log.read_text(errors="replace"):
            if self.nodes[-1].poll() is not None or time.monotonic() > deadline:
                tail = log.read_text(errors="replace")[-2000:]
                raise LabelgenError(f"ray start did not start the {name} within {self.timeout_s:.0f} s:\n{tail}", log)
            time.sleep(0.2)

    def __exit__(self, *exc) -> None:
        for node in reversed(self.nodes):
            if node.poll() is None:
                os.killpg(node.pid, signal.SIGTERM)  # the node stops the processes it started
                try:
                    node.wait(timeout=60)
                except subprocess.TimeoutExpired:
                    os.killpg(node.pid, signal.SIGKILL)
                    node.wait(timeout=30)
        if self._saved_token is None:
            os.environ.pop("RAY_AUTH_TOKEN_PATH", None)
        else:
            os.environ["RAY_AUTH_TOKEN_PATH"] = self._saved_token
        shutil.rmtree(self._tmp, ignore_errors=True)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
