"""labelgen on a Ray cluster: a real 2-node cluster on this machine (``ray start --head`` plus a second
``ray start --address``, one CPU each), output byte-identical to -j 1, resume, a node killed in the
middle of a run, and the errors for a missing ray package and an address where nothing answers."""

from __future__ import annotations

import importlib.util
import os
import signal
import socket
import sys
import threading
import time
from pathlib import Path

import pytest
from click.testing import CliRunner
from labelling import NO_TRUTH_SHARDS, label, label_logged, label_without_truth, output

from labelgen.cli import main
from labelgen.errors import LabelgenError
from labelgen.run import pieces
from labelgen.shards import read_info

needs_ray = pytest.mark.skipif(
    importlib.util.find_spec("ray") is None, reason="ray is not installed (pip install 'deepvio[ray]'; make test does)"
)
SHARDS_OF_3 = ("--shard-size", "3")  # the rendered's 6 pairs: shards of pairs 1-3 and 4-6


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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
    from ray_cluster import LocalCluster

    with LocalCluster(2) as local:
        yield local.address, local.nodes[1]


@needs_ray
def test_ray_cluster_gives_the_j1_shards_and_a_rerun_skips_them(
    rendered, reference_run, cluster, monkeypatch, tmp_path, caplog
):
    address, _ = cluster
    monkeypatch.setattr(pieces, "MIN_PIECE_PAIRS", 1)  # 2 CPUs, one shard of 6 pairs: cut into 2 ranges
    one_shard = ("--shard-size", "6")
    out = tmp_path / "ray"
    result = label(rendered, out, "--ray", address, *one_shard)
    assert result.exit_code == 0, result.output
    assert output(out) == output(reference_run(shard_size=6))
    again, skipped = label_logged(rendered, out, caplog, "--ray", address, *one_shard)
    assert again.exit_code == 0 and skipped == 1, again.output
    assert CliRunner().invoke(main, ["verify", str(out)]).exit_code == 0


@needs_ray
def test_a_node_killed_during_the_run_leaves_identical_shards(rendered, reference_run, cluster, monkeypatch, tmp_path):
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
    out = tmp_path / "ray-killed"
    result = label(rendered, out, "--ray", address, *SHARDS_OF_3)
    stop.set()
    killer.join(timeout=10)
    assert result.exit_code == 0, result.output
    assert killed, "no labelling task ran on the second node"
    assert output(out) == output(reference_run(shard_size=3))


def test_without_ray_installed_the_error_says_how_to_install_it(rendered, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    result = label(rendered, tmp_path / "out", "--ray", "auto")
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert "--ray needs the ray package" in result.output and "pip install 'deepvio[ray]'" in result.output


@needs_ray
def test_an_address_where_no_cluster_answers_fails_at_once(rendered, tmp_path):
    started = time.monotonic()
    port = free_port()
    result = label(rendered, tmp_path / "out", "--ray", f"127.0.0.1:{port}")
    assert result.exit_code == 1 and "Traceback" not in result.output, result.output
    assert f":{port}" in result.output and "no Ray cluster answers at" in result.output
    assert time.monotonic() - started < 60


@needs_ray
def test_a_sequence_without_ground_truth_keeps_its_world_frame_on_the_cluster(
    no_truth_street, no_truth_reference, cluster, tmp_path
):
    """The driver gives each shard the label chain's end pose of the one before, as with -j 1."""
    address, _ = cluster
    label_without_truth(no_truth_street, tmp_path, ray=address)
    assert output(tmp_path) == output(no_truth_reference)
    second = read_info(tmp_path / NO_TRUTH_SHARDS[1])
    assert second.start_pose_source == "labels" and second.start_pose is not None


@needs_ray
def test_a_failed_last_write_after_the_driver_detached_is_reported_and_a_rerun_finishes(
    rendered, reference_run, cluster, monkeypatch, tmp_path, caplog
):
    """The driver detaches from the cluster (on a thread) once every task is back, before it writes the
    last shard: when that write fails, the run says why and keeps the shard written before, and the next
    run attaches again and finishes with the -j 1 shards."""
    from labelgen.run import output as output_module
    from labelgen.run import ray_pool

    address, _ = cluster
    events = []
    release = ray_pool.RayPool.release

    def noted_release(self):
        events.append("release")
        release(self)

    def second_write_fails(path, payload):
        events.append(path.name)
        if len(events) > 2:  # the second shard: every result is back by then
            raise LabelgenError("cannot write the shard (disk full); no partial file is left", path)
        write_payload(path, payload)

    write_payload = output_module.write_payload
    monkeypatch.setattr(ray_pool.RayPool, "release", noted_release)
    monkeypatch.setattr(output_module, "write_payload", second_write_fails)
    out = tmp_path / "ray"
    result = label(rendered, out, "--ray", address, *SHARDS_OF_3)
    assert result.exit_code == 1 and "disk full" in result.output and "Traceback" not in result.output, result.output
    assert "release" in events[:2] and len(events) == 3  # released before the failing (second) write
    assert [p.name for p in out.glob("*.mcap")] == [n for n in events[:2] if n != "release"]
    monkeypatch.undo()
    again, skipped = label_logged(rendered, out, caplog, "--ray", address, *SHARDS_OF_3)
    assert again.exit_code == 0 and skipped == 1, again.output
    assert output(out) == output(reference_run(shard_size=3))
