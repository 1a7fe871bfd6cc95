"""The Foxglove world frame of a sequence without ground truth runs on across its shards: each shard
starts where the label chain of the shards before it ends, whatever order the shards finish in, with
-j 1 and -j 2, after an interrupted run and after a resume."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from labelling import NO_TRUTH_SHARDS, label_without_truth, output, shard_bytes, use_pool
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from scipy.spatial.transform import Rotation

from labelgen.errors import LabelgenError
from labelgen.run import RunProgress, pieces
from labelgen.run.start_poses import PENDING
from labelgen.shards import iter_records, mcap_format, read_info

NAMES = NO_TRUTH_SHARDS


def manifest(folder: Path) -> dict:
    return output(folder)[1]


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


def test_each_shard_starts_where_the_labels_before_it_end(no_truth_reference):
    assert sorted(shard_bytes(no_truth_reference)) == NAMES
    assert all(PENDING not in json.dumps(e) for e in manifest(no_truth_reference).values())
    infos = [read_info(no_truth_reference / name) for name in NAMES]
    records = [list(iter_records(no_truth_reference / name)) for name in NAMES]
    assert all(r.gt_T_prev_cur is None for rs in records for r in rs)
    assert [i.start_pose_source for i in infos] == ["labels"] * 3 and infos[0].start_pose == np.eye(4).tolist()
    B = mcap_format.BODY_T_OPTICAL
    for k in range(2):
        last = mcap_format.world_poses(records[k], infos[k].start_pose, ground_truth=False)[-1]
        assert np.array_equal(last, B @ np.array(infos[k + 1].start_pose) @ B.T)  # exactly, not nearly
    # what Foxglove shows: the /tf of all shards is the label trajectory of the whole sequence in one frame
    whole = mcap_format.world_poses([r for rs in records for r in rs], None, ground_truth=False)
    shown = [T for name in NAMES for T in tf_camera(no_truth_reference / name)]
    assert np.allclose(shown, whole, atol=1e-9)
    assert np.linalg.norm(whole[-1][:3, 3]) > 1.0  # the camera moved: a restart at the origin would show


def test_j2_gives_the_bytes_of_j1(no_truth_street, no_truth_reference, tmp_path):
    label_without_truth(no_truth_street, tmp_path, workers=2)
    assert shard_bytes(tmp_path) == shard_bytes(no_truth_reference)
    assert manifest(tmp_path) == manifest(no_truth_reference)


def test_shards_finished_before_their_predecessor_get_its_end_pose(
    no_truth_street, no_truth_reference, tmp_path, monkeypatch
):
    use_pool(monkeypatch)
    label_without_truth(no_truth_street, tmp_path)
    assert shard_bytes(tmp_path) == shard_bytes(no_truth_reference)
    assert manifest(tmp_path) == manifest(no_truth_reference)


def test_pieces_below_the_shard_finishing_last_first_give_the_one_pass_shards(
    no_truth_street, no_truth_reference, tmp_path, monkeypatch
):
    """Shards cut into pieces of one or two pairs and assembled by the driver, the last shard first: those
    assembled before their predecessor are written pending and restarted from their files."""
    monkeypatch.setattr(pieces, "MIN_PIECE_PAIRS", 1)
    use_pool(monkeypatch, workers=4)
    label_without_truth(no_truth_street, tmp_path)
    assert shard_bytes(tmp_path) == shard_bytes(no_truth_reference)
    assert manifest(tmp_path) == manifest(no_truth_reference)


def test_interrupted_run_keeps_the_shards_after_a_failed_one_and_the_next_run_gives_them_their_start(
    no_truth_street, no_truth_reference, tmp_path, monkeypatch
):
    """Shard 1 fails after shards 3 and 2 are labelled: those are written from the origin and listed as
    pending; the next run labels shard 1 only and restarts 2 and 3 from their files."""
    use_pool(monkeypatch, fail_on=NAMES[0])
    with pytest.raises(LabelgenError, match="cannot read the image"):
        label_without_truth(no_truth_street, tmp_path)
    entries = manifest(tmp_path)
    assert sorted(entries) == NAMES[1:] and all(entries[n]["start_pose"] == PENDING for n in NAMES[1:])
    assert all(read_info(tmp_path / n).start_pose is None for n in NAMES[1:])
    pools = use_pool(monkeypatch, last_first=False)
    progress = RunProgress()
    label_without_truth(no_truth_street, tmp_path, progress=progress)
    assert progress.skipped == NAMES[1:] and pools[0].labelled == [NAMES[0]]
    assert shard_bytes(tmp_path) == shard_bytes(no_truth_reference)
    assert manifest(tmp_path) == manifest(no_truth_reference)


def test_resume_reads_the_start_pose_from_the_shard_before_on_disk(
    no_truth_street, no_truth_reference, tmp_path, monkeypatch
):
    """The last shard deleted: the rerun labels it alone, its start from the second shard's metadata and
    records, and gives the same bytes."""
    shutil.copytree(no_truth_reference, tmp_path, dirs_exist_ok=True)
    (tmp_path / NAMES[-1]).unlink()
    pools = use_pool(monkeypatch, last_first=False)
    label_without_truth(no_truth_street, tmp_path)
    assert pools[0].labelled == [NAMES[-1]]
    assert shard_bytes(tmp_path) == shard_bytes(no_truth_reference)
    assert manifest(tmp_path) == manifest(no_truth_reference)
