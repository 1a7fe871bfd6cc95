"""Shard windows: division among ranks and workers, consecutive pairs, flips, shard checks."""

from __future__ import annotations

import random

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from labelgen.core import se3 as np_se3
from labelgen.errors import ShardNotFoundError
from labelgen.shards import find_shards, iter_records
from trainer.data import (
    Augmentation,
    DataConfig,
    ShardWindows,
    check_shards,
    draw_augmentation,
    flip_imu,
    pair_arrays,
    window_tensors,
)
from trainer.errors import DataError


def windows_seen(shards, rank: int, world: int, workers: int) -> list[tuple]:
    data = DataConfig(window=2, val_fraction=0.0, workers=workers)
    ds = ShardWindows(shards, data, (320, 128), split="all", shuffle=False, rank=rank, world=world)
    loader = DataLoader(ds, batch_size=1, num_workers=workers)
    return [tuple(batch["index_cur"][0].tolist()) for batch in loader]


@pytest.mark.parametrize("world, workers", [(2, 1), (2, 2)])
def test_windows_are_divided_among_ranks_and_workers(trainer_labels, world, workers):
    shards = find_shards([trainer_labels])
    alone = windows_seen(shards, 0, 1, 0)
    parts = [windows_seen(shards, r, world, workers) for r in range(world)]
    seen = [w for part in parts for w in part]
    assert len(alone) == 4 and sorted(seen) == sorted(alone)  # each window exactly once
    assert all(parts)


def test_windows_hold_consecutive_pairs_and_normalised_frames(trainer_labels):
    shards = find_shards([trainer_labels])
    ds = ShardWindows(shards, DataConfig(window=4, val_fraction=0.0), (320, 128), split="all", shuffle=False)
    item = next(iter(ds))
    assert item["index_cur"].tolist() == [1, 2, 3, 4]
    assert item["frames"].shape == (4, 2, 128, 320) and item["imu"].shape == (4, 11, 6)
    assert item["flow"].shape == (4, 2, 128, 320) and item["flow_valid"].dtype == torch.bool
    assert abs(float(item["frames"].mean())) < 2.0 and item["imu_valid"].all()


def test_flip_changes_signs_consistently(trainer_labels):
    record = next(iter_records(find_shards([trainer_labels])[0]))
    plain, flipped = pair_arrays(record, (320, 128), False), pair_arrays(record, (320, 128), True)
    np.testing.assert_array_equal(flipped["frames"], plain["frames"][..., ::-1])
    np.testing.assert_array_equal(flipped["flow"][0], -plain["flow"][0, :, ::-1])
    M = np.diag([-1.0, 1.0, 1.0, 1.0])
    mirrored = np_se3.log(M @ np_se3.exp(record.se3) @ M)
    np.testing.assert_allclose(flipped["se3"], mirrored, atol=1e-6)
    # the IMU mirror agrees with the camera mirror: a rotation rate seen in the camera frame mirrors as M
    R = record.T_cam_imu[:3, :3]
    gyro_cam = np.array([0.1, -0.2, 0.3])
    imu = np.concatenate([np.zeros(3), R.T @ gyro_cam])[None]
    flipped_cam = R @ flip_imu(imu, record.T_cam_imu)[0, 3:]
    np.testing.assert_allclose(flipped_cam, np_se3.log(M @ np_se3.exp(np.r_[gyro_cam, 0, 0, 0]) @ M)[:3], atol=1e-9)


def test_imu_bias_augmentation_adds_one_constant_bias_per_window(trainer_labels):
    records = list(iter_records(find_shards([trainer_labels])[0]))[:3]
    bias = (0.05, -0.02, 0.01, 0.003, -0.004, 0.002)
    plain = window_tensors(records, DataConfig(), (320, 128))
    biased = window_tensors(records, DataConfig(), (320, 128), Augmentation(imu_bias=bias))
    torch.testing.assert_close(biased["imu"] - plain["imu"], torch.tensor(bias).expand_as(plain["imu"]))
    for key in ("frames", "se3", "flow", "gt"):  # only the readings change
        torch.testing.assert_close(biased[key], plain[key], equal_nan=True)
    # off: the draws are those of before (flip and jitter only); on: six more, within the half-ranges
    drawing = random.Random(7)
    off = [draw_augmentation(DataConfig(flip=0.5), drawing) for _ in range(3)]
    assert all(a.imu_bias == (0.0,) * 6 for a in off)
    reference = random.Random(7)
    for _ in range(6):  # flip and jitter of each: two draws an augmentation, as before
        reference.random()
    assert drawing.random() == reference.random()
    on = [draw_augmentation(DataConfig(imu_bias=(0.1, 0.01)), random.Random(k)) for k in range(50)]
    drawn = np.array([a.imu_bias for a in on])
    assert np.all(np.abs(drawn[:, :3]) <= 0.1) and np.all(np.abs(drawn[:, 3:]) <= 0.01)
    assert np.abs(drawn[:, 3:]).max() > 0.008 and len({tuple(b) for b in drawn}) == 50
    assert DataConfig(imu_bias=(0.1, -1.0)).problems() == [
        "data.imu_bias must be 2 non-negative half-ranges (accel, gyro), found (0.1, -1.0)"
    ]


def test_channel_mismatch_and_missing_sequence_name_the_shards(trainer_labels):
    shards = find_shards([trainer_labels])
    with pytest.raises(DataError, match="grey images .* set model.in_channels=2"):
        check_shards(shards, use_imu=True, in_channels=6)
    with pytest.raises(ShardNotFoundError, match="no shards for sequence"):
        find_shards([trainer_labels], ["07"])


def test_shards_of_schema_1_stream_as_before(trainer_labels, tmp_path, monkeypatch):
    """A shard rewritten as the schema-1 writer wrote it (every metadata value JSON, no start_pose) gives
    the same windows as the current one."""
    import dataclasses
    import json

    from labelgen.shards import read_info, record, write_shard

    shard = find_shards([trainer_labels])[0]
    records, info = list(iter_records(shard)), read_info(shard)
    monkeypatch.setattr(record, "SCHEMA_VERSION", 1)
    monkeypatch.setattr(
        record.ShardInfo,
        "to_strings",
        lambda self: {
            k: json.dumps(v, sort_keys=True)
            for k, v in dataclasses.asdict(self).items()
            if k not in ("start_pose", "start_pose_source")
        },
    )
    old = tmp_path / shard.name
    write_shard(old, records, dataclasses.replace(info, schema_version=1, start_pose=None, start_pose_source=None))
    monkeypatch.undo()
    assert read_info(old).schema_version == 1 and read_info(old).start_pose is None
    data = DataConfig(window=2, val_fraction=0.0)
    new_items, old_items = (list(ShardWindows([p], data, (320, 128), split="all", shuffle=False)) for p in (shard, old))
    assert len(old_items) == len(new_items) > 0
    for a, b in zip(new_items, old_items, strict=True):
        assert a.keys() == b.keys()
        assert all(torch.equal(a[k], b[k]) if torch.is_tensor(a[k]) else a[k] == b[k] for k in a)
