"""A Ray cluster on this machine for the --ray tests and bench/throughput.py (test scaffolding)."""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from labelgen.errors import LabelgenError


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
