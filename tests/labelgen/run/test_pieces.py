"""Work below the shard: pair ranges planned for the workers and assembled in order give the bytes and
figures of labelling each shard in one pass, whatever order the ranges finish in, and a range whose
warm-up misses the shard's motion state is labelled again from it."""

from __future__ import annotations

import json
import logging
import os
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from labelgen import pieces, run, workers
from labelgen.config import load_config
from labelgen.errors import LabelgenError
from labelgen.run import RunProgress, label_dataset
from labelgen.shard_job import STAGES, PieceJob, ShardJob, label_piece
from labelgen.workers import InlinePool, start_method
from labelgen.workers import _taken_over as take_over

SIZE = {"labels.flow.width": 320, "labels.flow.height": 96}
# Pair 1 accepted, every later one rejected by the jump check against it: the shard's motion state stays
# pair 1's, which no warm-up from no state reaches (its pair is accepted, as nothing came before it).
STUCK = {"labels.registration.min_fitness": 0.1, "labels.registration.max_translation_jump": 1e-4}
MISSED = "the warm-up did not reach the shard's motion state"


@pytest.fixture(scope="module")
def data(tmp_path_factory, render_street) -> Path:
    root = tmp_path_factory.mktemp("pieces")
    render_street(root / "s", frames=7)
    return root


def shard_job(first: int, last: int, name: str = "s") -> ShardJob:
    return ShardJob("synthetic", "/data", name, {}, first, last, Path(f"/out/{name}_{first}-{last}.mcap"))


def output(folder: Path) -> tuple[dict[str, bytes], dict]:
    """The shards' bytes and the manifest's entries."""
    shards = {p.name: p.read_bytes() for p in sorted(folder.glob("*.mcap"))}
    return shards, json.loads((folder / "manifest.json").read_text())["shards"]


@pytest.fixture(scope="module")
def one_pass(data, tmp_path_factory):
    """-j 1 outputs (each shard labelled in one pass) for the configs the tests use, made once."""
    made = {}

    def get(**overrides):
        key = tuple(sorted(overrides.items()))
        if key not in made:
            out = tmp_path_factory.mktemp("one-pass")
            label_dataset("synthetic", data, out, config=load_config(None, {**SIZE, **overrides}), workers=1)
            made[key] = output(out)
        return made[key]

    return get


def test_plan_keeps_shards_whole_with_one_worker_and_cuts_them_for_more():
    jobs = [shard_job(1, 100), shard_job(101, 140)]
    assert [(p.first, p.last, p.warmup) for p in pieces.plan_pieces(jobs, 1)] == [(1, 100, 0), (101, 140, 0)]
    assert all(p.whole_shard for p in pieces.plan_pieces(jobs, 1))
    # 140 pairs, 2 workers: one cut, at 70 pairs, so that the workers take 70 each; longest first
    planned = pieces.plan_pieces(jobs, 2)
    assert [(p.first, p.last, p.warmup) for p in planned] == [(1, 70, 0), (101, 140, 0), (71, 100, pieces.WARMUP_PAIRS)]
    shares = [0, 0]
    for p in planned:  # handed out longest first to whichever worker is free (the one with less work)
        shares[shares.index(min(shares))] += p.pairs
    assert shares == [70, 70]
    # one shard: equal pieces, as many as workers unless that makes them shorter than MIN_PIECE_PAIRS
    assert [(p.first, p.last) for p in pieces.plan_pieces([shard_job(1, 40)], 2)] == [(1, 20), (21, 40)]
    # cuts on the shard's chunks, so that each piece compresses its own: 21 of 42 pairs is not one
    assert sorted((p.first, p.last) for p in pieces.plan_pieces([shard_job(1, 42)], 2)) == [(1, 20), (21, 42)]
    assert [p.pairs for p in pieces.plan_pieces([shard_job(1, 30)], 8)] == [10, 10, 10]
    three = [shard_job(1, 30), shard_job(31, 60), shard_job(61, 90)]
    assert sorted((p.first, p.last) for p in pieces.plan_pieces(three, 2)) == [(1, 30), (31, 46), (47, 60), (61, 90)]
    # many shards already keep the workers busy: none is cut
    many = [shard_job(1 + 100 * i, 100 * (i + 1)) for i in range(8)]
    assert len(pieces.plan_pieces(many, 2)) == 8


class LastFirstPool(InlinePool):
    """Labels in this process, but hands back the most recently submitted piece first, as a pool whose
    early pieces are slow would, and claims `workers` workers for the plan."""

    def __init__(self, cfg, on_pairs, workers: int):
        super().__init__(cfg, on_pairs)
        self.workers = workers

    def finished(self):
        if not self._todo:
            return []
        piece = self._todo.pop()
        return [label_piece(piece, self._cfg, tick=lambda: self._on_pairs(1))]


@pytest.mark.parametrize(("overrides", "redone"), [({}, None), (STUCK, 2)])
def test_pieces_finishing_in_any_order_give_the_one_pass_shards(
    data, tmp_path, monkeypatch, caplog, one_pass, overrides, redone
):
    """6 pairs in one shard cut into 3 pieces, handed back last first."""
    monkeypatch.setattr(pieces, "MIN_PIECE_PAIRS", 1)
    monkeypatch.setattr(run, "_pool", lambda todo, cfg, workers, ray, run: LastFirstPool(cfg, run.on_pairs, 3))
    cfg = load_config(None, {**SIZE, **overrides})
    counted = []
    with caplog.at_level(logging.DEBUG, logger="labelgen.pieces"):
        summary = label_dataset(
            "synthetic", data, tmp_path, config=cfg, workers=2, progress=RunProgress(on_pairs=counted.append)
        )
    assert output(tmp_path) == one_pass(**overrides)
    assert sum(counted) == 6  # warm-up pairs and pairs labelled again are not counted twice
    # and timed once each, every stage of each pair (the driver's encoding and writing shared out)
    assert summary.timed_pairs == 6 and list(summary.seconds) == [*STAGES, "pair"]
    assert all(s > 0 for s in summary.seconds.values())
    assert max(summary.seconds.values()) == summary.seconds["pair"]
    if redone is not None:
        assert caplog.text.count(MISSED) == redone


class ReleaseRecordingPool(LastFirstPool):
    """LastFirstPool noting, in the run's events, each release() with how many pieces were still out."""

    def __init__(self, cfg, on_pairs, workers: int, events: list):
        super().__init__(cfg, on_pairs, workers)
        self.events = events

    def release(self):
        self.events.append(("release", len(self._todo)))


def test_the_pool_is_released_once_every_piece_is_back_and_before_the_last_shard_is_written(
    data, tmp_path, monkeypatch, one_pass
):
    """Two shards of 3 pairs, each cut into pieces, and with STUCK pieces labelled again after their first
    result: release() comes once, when no piece is out or to come, before the last shard's write."""
    monkeypatch.setattr(pieces, "MIN_PIECE_PAIRS", 1)
    events: list = []
    monkeypatch.setattr(
        run, "_pool", lambda todo, cfg, workers, ray, run: ReleaseRecordingPool(cfg, run.on_pairs, 4, events)
    )
    write_payload = run.write_payload
    monkeypatch.setattr(
        run, "write_payload", lambda path, payload: (events.append(("write", path.name)), write_payload(path, payload))
    )
    cfg = load_config(None, {**SIZE, **STUCK, "shard_size": 3})
    label_dataset("synthetic", data, tmp_path, config=cfg, workers=2)
    releases = [e for e in events if e[0] == "release"]
    assert releases == [("release", 0)]
    writes = [e for e in events if e[0] == "write"]
    assert len(writes) == 2 and events.index(releases[0]) < events.index(writes[-1])


class ClaimingPool(InlinePool):
    """Labels in this process, handing pieces back in the order they were given, and claims `workers`
    workers for the plan."""

    def __init__(self, cfg, on_pairs, workers: int):
        super().__init__(cfg, on_pairs)
        self.workers = workers


def test_the_driver_places_the_chunks_that_the_workers_compressed(data, tmp_path, monkeypatch, one_pass):
    """6 pairs in one shard cut into 3 pieces: each piece comes back with its chunks compressed, and the
    shard the driver writes holds them as they are: the one-pass shard."""
    monkeypatch.setattr(pieces, "MIN_PIECE_PAIRS", 1)
    monkeypatch.setattr(run, "_pool", lambda todo, cfg, workers, ray, run: ClaimingPool(cfg, run.on_pairs, 3))
    results = []
    labelled = workers.label_piece
    monkeypatch.setattr(workers, "label_piece", lambda p, *a, **k: results.append(labelled(p, *a, **k)) or results[-1])
    label_dataset("synthetic", data, tmp_path, config=load_config(None, SIZE), workers=2)
    assert [(r.piece.first, r.piece.last, len(r.chunks)) for r in results] == [(1, 2, 1), (3, 4, 1), (5, 6, 1)]
    shard = (tmp_path / "s_000001-000006.mcap").read_bytes()
    assert all(chunk.record in shard for r in results for chunk in r.chunks)
    assert output(tmp_path) == one_pass()


@pytest.mark.parametrize("method", ["fork", "spawn"])  # Linux's default, and the one elsewhere
def test_j2_on_one_shard_uses_both_workers_and_relabels_a_missed_state(
    data, tmp_path, monkeypatch, one_pass, caplog, method
):
    monkeypatch.setenv("LABELGEN_START_METHOD", method)
    monkeypatch.setattr(pieces, "MIN_PIECE_PAIRS", 2)  # pieces of 4 and 2 pairs (cut on a chunk) in workers
    handed = tmp_path / "tmp"
    handed.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(handed))
    taken = []
    monkeypatch.setattr(workers, "_taken_over", lambda path: taken.append(path) or take_over(path))
    counted = []
    with caplog.at_level(logging.DEBUG, logger="labelgen.pieces"):
        label_dataset(
            "synthetic", data, tmp_path, config=load_config(None, {**SIZE, **STUCK}), workers=2,
            progress=RunProgress(on_pairs=counted.append),
        )  # fmt: skip
    assert output(tmp_path) == one_pass(**STUCK)
    assert f"s_000001-000006.mcap pairs 5-6: {MISSED}" in caplog.text
    assert sum(counted) == 6
    # the worker's pieces came back through files of a folder of the run's own, gone after it
    assert taken and all(Path(p).parent.parent == handed for p in taken) and not any(handed.iterdir())


def test_a_worker_that_cannot_hand_its_labels_over_says_where(monkeypatch, tmp_path):
    piece = PieceJob(shard_job(1, 3), 1, 3)
    monkeypatch.setattr(workers, "label_piece", lambda piece, cfg, tick: "the labels")
    monkeypatch.setattr(workers, "_TICKS", None)
    monkeypatch.setattr(workers, "_HANDOVER", str(tmp_path / "gone"))
    with pytest.raises(LabelgenError, match=r"cannot hand the labels of s_1-3.mcap over through .*gone"):
        workers._label_in_worker(piece, None)
    monkeypatch.setattr(workers, "_HANDOVER", str(tmp_path))
    path = workers._label_in_worker(piece, None)
    assert workers._taken_over(path) == "the labels" and not Path(path).exists()


def test_a_new_run_removes_the_handover_folders_that_killed_runs_left(monkeypatch, tmp_path):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    monkeypatch.setattr(socket, "gethostname", lambda: "node-7")
    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead, alive = int(gone.stdout), os.getpid()
    names = (f"node_7-{dead}", f"node_7-{alive}", f"other-{dead}")
    left = {name: tmp_path / f"labelgen-pieces-{name}-x" for name in names}
    for folder in left.values():
        folder.mkdir()
        (folder / "piece.pickle").write_bytes(b"labels")
    new = Path(workers.handover_folder())
    assert not left[f"node_7-{dead}"].exists()  # its run is gone
    assert left[f"node_7-{alive}"].exists() and left[f"other-{dead}"].exists()  # running, or another machine's
    assert new.parent == tmp_path and new.name.startswith(f"labelgen-pieces-node_7-{alive}-")
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "gone"))
    with pytest.raises(LabelgenError, match=r"temporary folder .*gone .*set TMPDIR to a writable folder"):
        workers.handover_folder()


def test_start_method_is_fork_on_linux_and_a_bad_choice_is_one_line(monkeypatch):
    monkeypatch.delenv("LABELGEN_START_METHOD", raising=False)
    assert start_method() == ("fork" if sys.platform == "linux" else "spawn")
    monkeypatch.setenv("LABELGEN_START_METHOD", "spawn")
    assert start_method() == "spawn"
    monkeypatch.setenv("LABELGEN_START_METHOD", "thread")
    with pytest.raises(LabelgenError, match="LABELGEN_START_METHOD='thread': expected one of .*spawn"):
        start_method()


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")
def test_a_forked_worker_holds_no_copy_of_the_output_lock(tmp_path):
    """A worker that outlived its run (its parent killed) must not keep the folder locked."""
    with run.OutputFolder(tmp_path) as folder:
        fd = folder._lock.fileno()
        pid = os.fork()
        if pid == 0:  # the child: its copy of the lock descriptor is closed
            try:
                os.fstat(fd)
                os._exit(1)
            except OSError:
                os._exit(0)
        _, status = os.waitpid(pid, 0)
        assert os.waitstatus_to_exitcode(status) == 0
        with pytest.raises(LabelgenError, match="another labelgen run"):  # the parent still holds it
            run.OutputFolder(tmp_path).__enter__()
    with run.OutputFolder(tmp_path):
        pass
