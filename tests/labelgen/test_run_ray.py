"""labelgen on a Ray cluster: a real 2-node cluster on this machine (``ray start --head`` plus a second
``ray start --address``, one CPU each), output byte-identical to -j 1, resume, a node killed in the
middle of a run, and the errors for a missing ray package and an address where nothing answers."""

from __future__ import annotations

import importlib.util
import json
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
from pathlib import Path

import pytest
from click.testing import CliRunner

import labelgen
from labelgen import pieces
from labelgen.cli import main
from labelgen.synth.config import SynthConfig
from labelgen.synth.sequence import render_sequence

needs_ray = pytest.mark.skipif(
    importlib.util.find_spec("ray") is None, reason="ray is not installed (pip install 'deepvio[ray]'; make test does)"
)
RAY = Path(sys.executable).with_name("ray")
ARGS = ["--shard-size", "3", "--width", "320", "--height", "96"]
START_TIMEOUT_S = 120


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def label(root: Path, out: Path, *extra: str):
    return CliRunner().invoke(main, ["synthetic", "--root", str(root), "--out", str(out), *ARGS, *extra])


def output(folder: Path) -> tuple[dict[str, bytes], dict]:
    shards = {p.name: p.read_bytes() for p in sorted(folder.glob("*.mcap"))}
    return shards, json.loads((folder / "manifest.json").read_text())["shards"]


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    """7 frames: shards of pairs 1-3 and 4-6."""
    root = tmp_path_factory.mktemp("ray")
    cfg = SynthConfig.preset(
        "kitti", frames=7, width=496, height=150, fx=287.5, fy=287.5, cx=242.9, cy=74.1, moving=2, seed=9
    )
    render_sequence(cfg, root / "data" / "s")
    return root


@pytest.fixture(scope="module")
def reference(data) -> Path:
    out = data / "reference"
    result = label(data / "data", out, "-j", "1")
    assert result.exit_code == 0, result.output
    return out


class Node:
    """One ``ray start --block`` process of this test, with the Ray processes it started."""

    def __init__(self, args: list[str], env: dict, log: Path):
        self.log = log
        with open(log, "wb") as f:
            self.proc = subprocess.Popen(
                [str(RAY), "start", *args, "--block"], env=env, stdout=f, stderr=subprocess.STDOUT,
                start_new_session=True,
            )  # fmt: skip

    def wait_started(self) -> None:
        deadline = time.monotonic() + START_TIMEOUT_S
        while "Ray runtime started" not in self.log.read_text(errors="replace"):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.stop()
                pytest.fail(f"ray start did not start a node:\n{self.log.read_text(errors='replace')[-3000:]}")
            time.sleep(0.2)

    def children(self, pid: int) -> list[int]:
        """PIDs of the processes whose parent is pid."""
        out = []
        for stat in Path("/proc").glob("[0-9]*/stat"):
            try:
                fields = stat.read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(stat.parent.name))
        return out

    def raylet(self) -> int:
        (pid,) = [p for p in self.children(self.proc.pid) if _comm(p) == "raylet"]
        return pid

    def stop(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)  # the node drains and stops what it started
            try:
                self.proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(timeout=30)


def _comm(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/comm").read_text().strip()
    except OSError:
        return ""


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


@pytest.fixture(scope="module")
def cluster():
    """HOST:PORT of a 2-node local cluster (head and second node, one CPU each); yields (address, node 2)."""
    if not RAY.is_file():
        pytest.skip(f"the ray command is not beside {sys.executable}")
    tmp = Path(tempfile.mkdtemp(prefix="lgray-"))  # short: Ray's socket paths live below it
    token = tmp / "auth_token"
    token.write_text(secrets.token_hex(32))
    checkout = str(Path(labelgen.__file__).resolve().parents[1])  # the workers import this labelgen
    path = os.pathsep.join(p for p in (checkout, os.environ.get("PYTHONPATH")) if p)
    env = {**os.environ, "RAY_AUTH_TOKEN_PATH": str(token), "PYTHONPATH": path, "OMP_NUM_THREADS": "1"}
    env["RAY_GRACEFUL_SHUTDOWN_DRAIN_TIMEOUT_S"] = "2"  # a stopped node need not wait 30 s for its tasks
    common = ["--num-cpus", "1", "--node-ip-address", "127.0.0.1", "--object-store-memory", str(100 << 20)]
    port = free_port()
    head = Node(
        ["--head", "--port", str(port), *common, "--temp-dir", str(tmp / "t"), "--include-dashboard", "false",
         "--dashboard-port", str(free_port()), "--ray-client-server-port", str(free_port()), "--disable-usage-stats"],
        env, tmp / "head.log",
    )  # fmt: skip
    nodes = [head]
    try:
        head.wait_started()
        second = Node(
            ["--address", f"127.0.0.1:{port}", *common, "--node-manager-port", str(free_port())], env, tmp / "node2.log"
        )
        nodes.append(second)
        second.wait_started()
        with pytest.MonkeyPatch.context() as mp:
            mp.setenv("RAY_AUTH_TOKEN_PATH", str(token))
            yield f"127.0.0.1:{port}", second
    finally:
        for node in reversed(nodes):
            node.stop()
        shutil.rmtree(tmp, ignore_errors=True)


@needs_ray
def test_ray_cluster_gives_the_j1_shards_and_a_rerun_skips_them(data, reference, cluster, monkeypatch):
    address, _ = cluster
    monkeypatch.setattr(pieces, "MIN_PIECE_PAIRS", 1)  # 2 CPUs, 6 pairs: each shard is cut into 2 ranges
    out = data / "ray"
    result = label(data / "data", out, "--ray", address)
    assert result.exit_code == 0, result.output
    assert output(out) == output(reference)
    again = label(data / "data", out, "--ray", address)
    assert again.exit_code == 0 and "skipped 2 finished shard(s)" in again.output, again.output
    assert CliRunner().invoke(main, ["verify", str(out)]).exit_code == 0


@needs_ray
def test_a_node_killed_during_the_run_leaves_identical_shards(data, reference, cluster, monkeypatch):
    """SIGKILL the second node's raylet as soon as it runs a labelling task: Ray runs the task again on
    the head and the shards are those of -j 1."""
    address, second = cluster
    monkeypatch.setattr(pieces, "MIN_PIECE_PAIRS", 1)  # 4 tasks for the 2 CPUs
    raylet, stop, killed = second.raylet(), threading.Event(), []

    def kill_when_busy() -> None:
        while not stop.is_set():
            if any("ray::_label_task" in _cmdline(p) for p in second.children(raylet)):
                os.kill(raylet, signal.SIGKILL)
                killed.append(raylet)
                return
            time.sleep(0.05)

    killer = threading.Thread(target=kill_when_busy, daemon=True)
    killer.start()
    out = data / "ray-killed"
    result = label(data / "data", out, "--ray", address)
    stop.set()
    killer.join(timeout=10)
    assert result.exit_code == 0, result.output
    assert killed, "no labelling task ran on the second node"
    assert output(out) == output(reference)


def test_without_ray_installed_the_error_says_how_to_install_it(data, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    result = label(data / "data", tmp_path / "out", "--ray", "auto")
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert "--ray needs the ray package" in result.output and "pip install 'deepvio[ray]'" in result.output


@needs_ray
def test_an_address_where_no_cluster_answers_fails_at_once(data, tmp_path):
    started = time.monotonic()
    port = free_port()
    result = label(data / "data", tmp_path / "out", "--ray", f"127.0.0.1:{port}")
    assert result.exit_code == 1 and "Traceback" not in result.output, result.output
    assert f":{port}" in result.output and "no Ray cluster answers at" in result.output
    assert time.monotonic() - started < 60
