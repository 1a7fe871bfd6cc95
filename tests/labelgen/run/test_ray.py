"""labelgen on a Ray cluster: a real 2-node cluster on this machine (``ray start --head`` plus a second
``ray start --address``, one CPU each), output byte-identical to -j 1, resume, a node killed in the
middle of a run, and the errors for a missing ray package and an address where nothing answers."""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import socket
import sys
import threading
import time
from pathlib import Path

import pytest
from click.testing import CliRunner

from labelgen import pieces
from labelgen.cli import main
from labelgen.config import load_config
from labelgen.run import label_dataset
from labelgen.shards import read_info

needs_ray = pytest.mark.skipif(
    importlib.util.find_spec("ray") is None, reason="ray is not installed (pip install 'deepvio[ray]'; make test does)"
)
ARGS = ["--shard-size", "3", "--width", "320", "--height", "96"]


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
def data(tmp_path_factory, render_street) -> Path:
    """7 frames: shards of pairs 1-3 and 4-6."""
    root = tmp_path_factory.mktemp("ray")
    render_street(root / "data" / "s", frames=7)
    return root


@pytest.fixture(scope="module")
def reference(data) -> Path:
    out = data / "reference"
    result = label(data / "data", out, "-j", "1")
    assert result.exit_code == 0, result.output
    return out


def children(pid: int) -> list[int]:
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


def _read(path: str) -> str:
    try:
        return Path(path).read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
    except OSError:
        return ""


@pytest.fixture(scope="module")
def cluster():
    """(HOST:PORT of a 2-node local cluster, one CPU per node; the second node's ray start process)."""
    from labelgen.ray_workers import LocalCluster

    with LocalCluster(2) as local:
        yield local.address, local.nodes[1]


@needs_ray
def test_ray_cluster_gives_the_j1_shards_and_a_rerun_skips_them(data, reference, cluster, monkeypatch):
    address, _ = cluster
    monkeypatch.setattr(pieces, "MIN_PIECE_PAIRS", 1)  # 2 CPUs, one shard of 6 pairs: cut into 2 ranges
    one_shard = ("--shard-size", "6")
    assert label(data / "data", data / "reference6", "-j", "1", *one_shard).exit_code == 0
    out = data / "ray"
    result = label(data / "data", out, "--ray", address, *one_shard)
    assert result.exit_code == 0, result.output
    assert output(out) == output(data / "reference6")
    again = label(data / "data", out, "--ray", address, *one_shard)
    assert again.exit_code == 0 and "skipped 1 finished shard(s)" in again.output, again.output
    assert CliRunner().invoke(main, ["verify", str(out)]).exit_code == 0


@needs_ray
def test_a_node_killed_during_the_run_leaves_identical_shards(data, reference, cluster, monkeypatch):
    """SIGKILL the second node's raylet as soon as it runs a labelling task: Ray runs the task again on
    the head and the shards are those of -j 1."""
    address, second = cluster
    monkeypatch.setattr(pieces, "MIN_PIECE_PAIRS", 1)  # shards of 3 pairs for 2 CPUs: one task per shard
    (raylet,) = [p for p in children(second.pid) if _read(f"/proc/{p}/comm") == "raylet"]
    stop, killed = threading.Event(), []

    def kill_when_busy() -> None:
        while not stop.is_set():
            if any("ray::_label_task" in _read(f"/proc/{p}/cmdline") for p in children(raylet)):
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


@needs_ray
def test_a_sequence_without_ground_truth_keeps_its_world_frame_on_the_cluster(tmp_path, cluster, render_street):
    """The driver gives each shard the label chain's end pose of the one before, as with -j 1."""
    address, _ = cluster
    root = tmp_path / "kitti"
    render_street(root, frames=7)
    (root / "poses" / "00.txt").unlink()  # no ground truth
    config = load_config(None, {"labels.flow.width": 320, "labels.flow.height": 96, "shard_size": 3})
    options = {"raw_root": root / "raw"}
    for out, ray in ((tmp_path / "j1", None), (tmp_path / "ray", address)):
        label_dataset("kitti", root, out, sequences=["00"], reader_options=options, config=config, ray=ray)
    assert output(tmp_path / "ray") == output(tmp_path / "j1")
    second = read_info(tmp_path / "ray" / "00_000004-000006.mcap")
    assert second.start_pose_source == "labels" and second.start_pose is not None


@needs_ray
def test_a_failed_last_write_after_the_driver_detached_is_reported_and_a_rerun_finishes(
    data, reference, cluster, monkeypatch, tmp_path
):
    """The driver detaches from the cluster (on a thread) once every task is back, before it writes the
    last shard: when that write fails, the run says why and keeps the shard written before, and the next
    run attaches again and finishes with the -j 1 shards."""
    from labelgen import ray_workers, run, shard_job

    address, _ = cluster
    events = []
    release = ray_workers.RayPool.release

    def noted_release(self):
        events.append("release")
        release(self)

    def second_write_fails(path, payload):
        events.append(path.name)
        if len(events) > 2:  # the second shard: every result is back by then
            raise shard_job.LabelgenError("cannot write the shard (disk full); no partial file is left", path)
        shard_job.write_payload(path, payload)

    monkeypatch.setattr(ray_workers.RayPool, "release", noted_release)
    monkeypatch.setattr(run, "write_payload", second_write_fails)
    out = tmp_path / "ray"
    result = label(data / "data", out, "--ray", address)
    assert result.exit_code == 1 and "disk full" in result.output and "Traceback" not in result.output, result.output
    assert "release" in events[:2] and len(events) == 3  # released before the failing (second) write
    assert [p.name for p in out.glob("*.mcap")] == [n for n in events[:2] if n != "release"]
    monkeypatch.undo()
    again = label(data / "data", out, "--ray", address)
    assert again.exit_code == 0 and "skipped 1 finished shard(s)" in again.output, again.output
    assert output(out) == output(reference)
