"""Work below the shard: pair ranges planned for the workers and assembled in order give the bytes and
figures of labelling each shard in one pass, whatever order the ranges finish in, and a range whose
warm-up misses the shard's motion state is labelled again from it."""

from __future__ import annotations

import logging
import os
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
from labelling import config, output, use_pool

from labelgen.errors import LabelgenError
from labelgen.run import RunProgress, label_dataset, local_pool, pieces
from labelgen.run import output as output_module
from labelgen.run.jobs import PieceJob, ShardJob
from labelgen.run.label import STAGES
from labelgen.run.local_pool import _taken_over as take_over
from labelgen.run.local_pool import start_method

# Pair 1 accepted, every later one rejected by the jump check against it: the shard's motion state stays
# pair 1's, which no warm-up from no state reaches (its pair is accepted, as nothing came before it).
STUCK = {"labels.registration.min_fitness": 0.1, "labels.registration.max_translation_jump": 1e-4}
MISSED = "the warm-up did not reach the shard's motion state"
ONE_SHARD = {"shard_size": 6}  # the rendered's 6 pairs in one shard


def shard_job(first: int, last: int, name: str = "s") -> ShardJob:
    return ShardJob("synthetic", "/data", name, {}, first, last, Path(f"/out/{name}_{first}-{last}.mcap"))


@pytest.fixture(scope="module")
def one_pass(reference_run):
    """one_pass(**overrides): the shards and manifest entries of the rendered labelled -j 1 in one shard."""
    return lambda **overrides: output(reference_run(**ONE_SHARD, **overrides))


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


@pytest.mark.parametrize(("overrides", "redone"), [({}, None), (STUCK, 2)])
def test_pieces_finishing_in_any_order_give_the_one_pass_shards(
    rendered, tmp_path, monkeypatch, caplog, one_pass, overrides, redone
):
    """6 pairs in one shard cut into 3 pieces, handed back last first."""
    monkeypatch.setattr(pieces, "MIN_PIECE_PAIRS", 1)
    use_pool(monkeypatch, workers=3)
    cfg = config(**ONE_SHARD, **overrides)
    counted = []
    with caplog.at_level(logging.DEBUG, logger="labelgen.run.pieces"):
        summary = label_dataset(
            "synthetic",
            rendered / "data",
            tmp_path,
            config=cfg,
            workers=2,
            progress=RunProgress(on_pairs=counted.append),
        )
    assert output(tmp_path) == one_pass(**overrides)
    assert sum(counted) == 6  # warm-up pairs and pairs labelled again are not counted twice
    # and timed once each, every stage of each pair (the driver's encoding and writing shared out)
    assert summary.timed_pairs == 6 and list(summary.seconds) == [*STAGES, "pair"]
    assert all(s > 0 for s in summary.seconds.values())
    assert max(summary.seconds.values()) == summary.seconds["pair"]
    if redone is not None:
        assert caplog.text.count(MISSED) == redone


def test_the_pool_is_released_once_every_piece_is_back_and_before_the_last_shard_is_written(
    rendered, tmp_path, monkeypatch
):
    """Two shards of 3 pairs, each cut into pieces, and with STUCK pieces labelled again after their first
    result: release() comes once, when no piece is out or to come, before the last shard's write."""
    monkeypatch.setattr(pieces, "MIN_PIECE_PAIRS", 1)
    pools = use_pool(monkeypatch, workers=4)
    released_at_write = []
    write_payload = output_module.write_payload

    def noted_write(path, payload):
        released_at_write.append(len(pools[0].released))
        write_payload(path, payload)

    monkeypatch.setattr(output_module, "write_payload", noted_write)
    label_dataset("synthetic", rendered / "data", tmp_path, config=config(**STUCK, shard_size=3), workers=2)
    assert pools[0].released == [0]  # once, with no piece to come
    assert len(released_at_write) == 2 and released_at_write[-1] == 1  # before the last shard's write


def test_the_driver_places_the_chunks_that_the_workers_compressed(rendered, tmp_path, monkeypatch, one_pass):
    """6 pairs in one shard cut into 3 pieces: each piece comes back with its chunks compressed, and the
    shard the driver writes holds them as they are: the one-pass shard."""
    monkeypatch.setattr(pieces, "MIN_PIECE_PAIRS", 1)
    pools = use_pool(monkeypatch, workers=3, last_first=False)
    label_dataset("synthetic", rendered / "data", tmp_path, config=config(**ONE_SHARD), workers=2)
    results = pools[0].results
    assert [(r.piece.first, r.piece.last, len(r.chunks)) for r in results] == [(1, 2, 1), (3, 4, 1), (5, 6, 1)]
    shard = (tmp_path / "s_000001-000006.mcap").read_bytes()
    assert all(chunk.record in shard for r in results for chunk in r.chunks)
    assert output(tmp_path) == one_pass()


@pytest.mark.parametrize("method", ["fork", "spawn"])  # Linux's default, and the one elsewhere
def test_j2_on_one_shard_uses_both_workers_and_relabels_a_missed_state(
    rendered, tmp_path, monkeypatch, one_pass, caplog, method
):
    monkeypatch.setenv("LABELGEN_START_METHOD", method)
    monkeypatch.setattr(pieces, "MIN_PIECE_PAIRS", 2)  # pieces of 4 and 2 pairs (cut on a chunk) in workers
    handed = tmp_path / "tmp"
    handed.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(handed))
    taken = []
    monkeypatch.setattr(local_pool, "_taken_over", lambda path: taken.append(path) or take_over(path))
    counted = []
    with caplog.at_level(logging.DEBUG, logger="labelgen.run.pieces"):
        label_dataset(
            "synthetic", rendered / "data", tmp_path / "out", config=config(**ONE_SHARD, **STUCK), workers=2,
            progress=RunProgress(on_pairs=counted.append),
        )  # fmt: skip
    assert output(tmp_path / "out") == one_pass(**STUCK)
    assert f"s_000001-000006.mcap pairs 5-6: {MISSED}" in caplog.text
    assert sum(counted) == 6
    # the worker's pieces came back through files of a folder of the run's own, gone after it
    assert taken and all(Path(p).parent.parent == handed for p in taken) and not any(handed.iterdir())


def test_a_worker_that_cannot_hand_its_labels_over_says_where(monkeypatch, tmp_path):
    piece = PieceJob(shard_job(1, 3), 1, 3)
    monkeypatch.setattr(local_pool, "label_piece", lambda piece, cfg, tick: "the labels")
    monkeypatch.setattr(local_pool, "_TICKS", None)
    monkeypatch.setattr(local_pool, "_HANDOVER", str(tmp_path / "gone"))
    with pytest.raises(LabelgenError, match=r"cannot hand the labels of s_1-3.mcap over through .*gone"):
        local_pool._label_in_worker(piece, None)
    monkeypatch.setattr(local_pool, "_HANDOVER", str(tmp_path))
    path = local_pool._label_in_worker(piece, None)
    assert local_pool._taken_over(path) == "the labels" and not Path(path).exists()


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
    new = Path(local_pool.handover_folder())
    assert not left[f"node_7-{dead}"].exists()  # its run is gone
    assert left[f"node_7-{alive}"].exists() and left[f"other-{dead}"].exists()  # running, or another machine's
    assert new.parent == tmp_path and new.name.startswith(f"labelgen-pieces-node_7-{alive}-")
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "gone"))
    with pytest.raises(LabelgenError, match=r"temporary folder .*gone .*set TMPDIR to a writable folder"):
        local_pool.handover_folder()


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
    with output_module.OutputFolder(tmp_path) as folder:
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
            output_module.OutputFolder(tmp_path).__enter__()
    with output_module.OutputFolder(tmp_path):
        pass
