"""The Foxglove world frame of a sequence without ground truth runs on across its shards: each shard
starts where the label chain of the shards before it ends, whatever order the shards finish in, with
-j 1 and -j 2, after an interrupted run and after a resume."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from scipy.spatial.transform import Rotation

from labelgen import pieces, run
from labelgen.config import load_config
from labelgen.errors import LabelgenError
from labelgen.run import PENDING, RunProgress, label_dataset
from labelgen.shard_job import label_piece
from labelgen.shards import iter_records, mcap_format, read_info
from labelgen.workers import InlinePool

# 8 pairs in shards of 3: 1-3, 4-6, 7-8
CONFIG = {"labels.flow.width": 320, "labels.flow.height": 96, "shard_size": 3}
NAMES = ["00_000001-000003.mcap", "00_000004-000006.mcap", "00_000007-000008.mcap"]


@pytest.fixture(scope="module")
def data(tmp_path_factory, render_street) -> Path:
    """A synthetic sequence in the KITTI odometry layout with its poses file removed: no ground truth."""
    root = tmp_path_factory.mktemp("world") / "kitti"
    render_street(root, frames=9)
    (root / "poses" / "00.txt").unlink()
    return root


def label(data: Path, out: Path, workers: int = 1, progress: RunProgress | None = None):
    cfg = load_config(None, CONFIG)
    options = {"raw_root": data / "raw"}
    return label_dataset(
        "kitti", data, out, sequences=["00"], reader_options=options, config=cfg, workers=workers, progress=progress
    )


def shard_bytes(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.glob("*.mcap"))}


def manifest(folder: Path) -> dict:
    return json.loads((folder / "manifest.json").read_text())["shards"]


@pytest.fixture(scope="module")
def one_pass(data, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("j1")
    label(data, out)
    return out


def tf_camera(path: Path) -> list[np.ndarray]:
    """world -> camera (4, 4) of every /tf message, decoded with the official decoder; no camera_gt."""
    poses = []
    with open(path, "rb") as f:
        for _, _, _, tf in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(["/tf"]):
            links = {t.child_frame_id: t for t in tf.transforms}
            assert "camera_gt" not in links  # no ground truth, no ground-truth camera
            t = links["camera"]
            T = np.eye(4)
            T[:3, :3] = Rotation.from_quat([t.rotation.x, t.rotation.y, t.rotation.z, t.rotation.w]).as_matrix()
            T[:3, 3] = t.translation.x, t.translation.y, t.translation.z
            poses.append(T)
    return poses


def test_each_shard_starts_where_the_labels_before_it_end(one_pass):
    assert sorted(shard_bytes(one_pass)) == NAMES
    assert all(PENDING not in json.dumps(e) for e in manifest(one_pass).values())
    infos = [read_info(one_pass / name) for name in NAMES]
    records = [list(iter_records(one_pass / name)) for name in NAMES]
    assert all(r.gt_T_prev_cur is None for rs in records for r in rs)
    assert [i.start_pose_source for i in infos] == ["labels"] * 3 and infos[0].start_pose == np.eye(4).tolist()
    B = mcap_format.BODY_T_OPTICAL
    for k in range(2):
        last = mcap_format.world_poses(records[k], infos[k].start_pose, ground_truth=False)[-1]
        assert np.array_equal(last, B @ np.array(infos[k + 1].start_pose) @ B.T)  # exactly, not nearly
    # what Foxglove shows: the /tf of all shards is the label trajectory of the whole sequence in one frame
    whole = mcap_format.world_poses([r for rs in records for r in rs], None, ground_truth=False)
    shown = [T for name in NAMES for T in tf_camera(one_pass / name)]
    assert np.allclose(shown, whole, atol=1e-9)
    assert np.linalg.norm(whole[-1][:3, 3]) > 1.0  # the camera moved: a restart at the origin would show


def test_j2_gives_the_bytes_of_j1(data, one_pass, tmp_path):
    label(data, tmp_path, workers=2)
    assert shard_bytes(tmp_path) == shard_bytes(one_pass)
    assert manifest(tmp_path) == manifest(one_pass)


class LastFirstPool(InlinePool):
    """Labels in this process, the most recently submitted shard first: each shard finishes before the
    one before it. fail_on: a shard whose labelling fails, as a corrupt image would make it; workers: the
    count the plan cuts pieces for."""

    def __init__(self, cfg, on_pairs, fail_on: str | None = None, workers: int = 1):
        super().__init__(cfg, on_pairs)
        self.fail_on, self.workers = fail_on, workers

    def finished(self):
        if not self._todo:
            return []
        piece = self._todo.pop()
        if piece.shard.name == self.fail_on:
            raise LabelgenError("cannot read the image", piece.shard.path)
        return [label_piece(piece, self._cfg, tick=lambda: self._on_pairs(1))]


def test_shards_finished_before_their_predecessor_get_its_end_pose(data, one_pass, tmp_path, monkeypatch):
    monkeypatch.setattr(run, "_pool", lambda todo, cfg, workers, ray, progress: LastFirstPool(cfg, progress.on_pairs))
    label(data, tmp_path)
    assert shard_bytes(tmp_path) == shard_bytes(one_pass)
    assert manifest(tmp_path) == manifest(one_pass)


def test_pieces_below_the_shard_finishing_last_first_give_the_one_pass_shards(data, one_pass, tmp_path, monkeypatch):
    """Shards cut into pieces of one or two pairs and assembled by the driver, the last shard first: those
    assembled before their predecessor are written pending and restarted from their files."""
    monkeypatch.setattr(pieces, "MIN_PIECE_PAIRS", 1)
    monkeypatch.setattr(
        run, "_pool", lambda todo, cfg, workers, ray, progress: LastFirstPool(cfg, progress.on_pairs, workers=4)
    )
    label(data, tmp_path)
    assert shard_bytes(tmp_path) == shard_bytes(one_pass)
    assert manifest(tmp_path) == manifest(one_pass)


def test_interrupted_run_keeps_the_shards_after_a_failed_one_and_the_next_run_gives_them_their_start(
    data, one_pass, tmp_path, monkeypatch
):
    """Shard 1 fails after shards 3 and 2 are labelled: those are written from the origin and listed as
    pending; the next run labels shard 1 only and restarts 2 and 3 from their files."""
    monkeypatch.setattr(
        run, "_pool", lambda todo, cfg, workers, ray, progress: LastFirstPool(cfg, progress.on_pairs, NAMES[0])
    )
    with pytest.raises(LabelgenError, match="cannot read the image"):
        label(data, tmp_path)
    entries = manifest(tmp_path)
    assert sorted(entries) == NAMES[1:] and all(entries[n]["start_pose"] == PENDING for n in NAMES[1:])
    assert all(read_info(tmp_path / n).start_pose is None for n in NAMES[1:])
    RecordingPool.labelled = []
    monkeypatch.setattr(run, "_pool", lambda todo, cfg, workers, ray, progress: RecordingPool(cfg, progress.on_pairs))
    progress = RunProgress()
    label(data, tmp_path, progress=progress)
    assert progress.skipped == NAMES[1:] and RecordingPool.labelled == [NAMES[0]]
    assert shard_bytes(tmp_path) == shard_bytes(one_pass)
    assert manifest(tmp_path) == manifest(one_pass)


class RecordingPool(InlinePool):
    """InlinePool that notes the shards it labels."""

    labelled: list[str] = []

    def finished(self):
        if self._todo:
            RecordingPool.labelled.append(self._todo[0].shard.name)
        return super().finished()


def test_resume_reads_the_start_pose_from_the_shard_before_on_disk(data, one_pass, tmp_path, monkeypatch):
    """The last shard deleted: the rerun labels it alone, its start from the second shard's metadata and
    records, and gives the same bytes."""
    shutil.copytree(one_pass, tmp_path, dirs_exist_ok=True)
    (tmp_path / NAMES[-1]).unlink()
    RecordingPool.labelled = []
    monkeypatch.setattr(run, "_pool", lambda todo, cfg, workers, ray, progress: RecordingPool(cfg, progress.on_pairs))
    label(data, tmp_path)
    assert RecordingPool.labelled == [NAMES[-1]]
    assert shard_bytes(tmp_path) == shard_bytes(one_pass)
    assert manifest(tmp_path) == manifest(one_pass)
