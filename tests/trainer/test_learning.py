"""What makes the student learn: input/output statistics, residual fusion, bounded status, carried state
over streams of windows, and the IMU baselines that evaluation compares it with."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from training import params, small_config

from labelgen.core.geometry import rotation_angle_deg
from labelgen.shards import find_shards, iter_records
from trainer import baselines, checkpoint
from trainer.config import from_dict
from trainer.data import FLIP_SE3, DataConfig, flip_imu, is_validation
from trainer.evaluate import sequence_records
from trainer.models import DeepVIO, ModelConfig
from trainer.models.deepvio import StatusUpdateConfig, update_status
from trainer.models.fc_fusion import FCFusion
from trainer.models.lstm_imu import LSTMIMU
from trainer.stats import training_statistics
from trainer.streams import StreamBatches, StreamState
from trainer.train import train


def _readings(shards):
    records = [r for p in shards for r in iter_records(p)]
    imu = [(np.concatenate([r.imu_accel, r.imu_gyro], 1), r.T_cam_imu) for r in records if r.imu_valid]
    return records, imu


def test_statistics_are_those_of_the_augmented_stream(trainer_labels):
    shards = find_shards([trainer_labels])
    records, imu = _readings(shards)
    raw = np.concatenate([x for x, _ in imu])
    flipped = np.concatenate([flip_imu(x, T) for x, T in imu])
    se3 = np.array([r.se3 for r in records if r.valid_pair])
    plain = training_statistics(shards, flip=0.0)
    np.testing.assert_allclose(plain.imu_mean, raw.mean(0), rtol=1e-9)
    np.testing.assert_allclose(plain.imu_std, raw.std(0), rtol=1e-6)
    np.testing.assert_allclose(plain.se3_std, se3.std(0), rtol=1e-6)
    mirrored = training_statistics(shards, flip=1.0)
    np.testing.assert_allclose(mirrored.imu_mean, flipped.mean(0), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(mirrored.se3_mean, (se3 * FLIP_SE3).mean(0), rtol=1e-9, atol=1e-12)
    half = training_statistics(shards, flip=0.5)
    both = np.concatenate([raw, flipped])
    np.testing.assert_allclose(half.imu_std, both.std(0), rtol=1e-6)
    assert abs(half.imu_mean[4]) < abs(plain.imu_mean[4]) + 1e-12  # the flip cancels the mean yaw rate
    assert plain.mean_step > 0.3  # ~0.9 m per pair on the synthetic street


def test_statistics_travel_in_the_checkpoint_and_scale_both_heads(tmp_path):
    model = DeepVIO(ModelConfig.small(in_channels=2))
    imu_mean, imu_std = [0.1, 9.8, 0.2, 0.0, 0.01, 0.0], [0.5, 0.3, 0.6, 0.02, 0.05, 0.02]
    se3_mean, se3_std = [0.0, 0.01, 0.0, 0.0, 0.0, 0.9], [0.002, 0.02, 0.002, 0.02, 0.01, 0.2]
    model.set_statistics(imu_mean, imu_std, se3_mean, se3_std)
    torch.nn.init.zeros_(model.imu_net.head.weight)
    torch.nn.init.zeros_(model.imu_net.head.bias)
    x, _ = model.imu_net(torch.randn(2, 11, 6), torch.zeros(2, 6))
    np.testing.assert_allclose(x.detach().numpy(), np.tile(se3_mean, (2, 1)), atol=1e-7)  # head 0 -> the mean
    checkpoint.save(tmp_path / "m.pt", model_config=model.config.to_dict(), model=model.state_dict(), train_config={})
    loaded, _ = checkpoint.load_model(tmp_path / "m.pt")
    np.testing.assert_allclose(loaded.imu_net.imu_std.numpy(), imu_std, rtol=1e-6)
    np.testing.assert_allclose(loaded.fusion.se3_std.numpy(), se3_std, rtol=1e-6)


@pytest.mark.parametrize("residual", [True, False])
def test_fusion_residual_corrects_imu_se3(residual):
    fusion = FCFusion(40, (16, 8), 6, dropout=0.5, residual=residual).train()
    fusion.se3_mean.copy_(torch.tensor([0.0, 0.01, 0.0, 0.0, 0.0, 0.9]))
    torch.nn.init.zeros_(fusion.layers[-1].weight)
    torch.nn.init.zeros_(fusion.layers[-1].bias)
    imu_se3 = torch.randn(3, 6) * 0.1
    out = fusion(imu_se3, torch.randn(3, 10, 2, 2))
    want = imu_se3 if residual else fusion.se3_mean.expand(3, 6)
    torch.testing.assert_close(out, want)


def test_paper_fusion_drops_imu_inputs_too_and_ours_spares_them():
    torch.manual_seed(0)
    for residual, spared in ((False, False), (True, True)):
        fusion = FCFusion(4, (), 6, dropout=0.99, residual=residual)  # only the input dropout
        imu_se3, off = torch.ones(64, 6), torch.zeros(64, 4, 1, 1)
        fusion.eval()
        clean = fusion(imu_se3, off)
        fusion.train()
        assert torch.allclose(fusion(imu_se3, off), clean) == spared


def test_status_bound_limits_each_component():
    cfg = StatusUpdateConfig(bound=(0.5, 0.02))
    S = torch.tensor([[1.0, -2.0, 0.1, 0.5, -0.5, 0.01]])
    torch.testing.assert_close(cfg.clamp(S), torch.tensor([[0.5, -0.5, 0.1, 0.02, -0.02, 0.01]]))
    assert StatusUpdateConfig().clamp(S) is S  # unbounded, as the paper
    assert StatusUpdateConfig(bound=(-1.0, 0.0)).problems()
    # the update applies it after every step: a target far away pulls S to the bound and no further
    far = torch.tensor([[0.0, 0.0, 0.0, 5.0, 5.0, 5.0]])  # VIO-se3 [omega, rho]

    def imu_se3_of(s: torch.Tensor) -> torch.Tensor:  # an IMU-se3 whose translation is S's accel half
        return torch.cat([torch.zeros_like(s[:, :3]), s[:, :3]], 1)

    bounded = update_status(imu_se3_of, torch.zeros(1, 6), far, StatusUpdateConfig(iterations=20, bound=(0.5, 0.02)))
    free = update_status(imu_se3_of, torch.zeros(1, 6), far, StatusUpdateConfig(iterations=20))
    torch.testing.assert_close(bounded[0, :3], torch.full((3,), 0.5))
    assert float(free[0, :3].min()) > 1.0


def test_gyro_integration_gives_the_true_rotation(trainer_labels):
    records = sequence_records([trainer_labels], "s")
    errors = [rotation_angle_deg(baselines.gyro_rotation(r).T @ r.gt_T_prev_cur[:3, :3]) for r in records]
    angles = [rotation_angle_deg(r.gt_T_prev_cur[:3, :3]) for r in records]
    assert max(errors) < 0.05 and max(angles) > 0.1, (errors, angles)  # bias and noise only
    T = baselines.gyro_constant_speed(records, 0.9)
    np.testing.assert_allclose(T[:, :3, 3], np.tile([0.0, 0.0, 0.9], (len(records), 1)))


def test_strapdown_from_the_true_start_follows_the_ground_truth(trainer_labels):
    records = sequence_records([trainer_labels], "s")
    from labelgen.core.geometry import chain

    gt = chain(np.stack([r.gt_T_prev_cur for r in records]))
    ours = chain(baselines.strapdown(records))
    drift = np.linalg.norm(ours[:, :3, 3] - gt[:, :3, 3], axis=1)
    assert drift[-1] < 0.05 * np.linalg.norm(gt[-1, :3, 3]), drift  # 8 pairs: a few cm at most


def _stream_batches(trainer_labels, **data):
    config = DataConfig(**({"window": 2, "workers": 0, "val_fraction": 0.25, "val_block": 1} | data))
    stream = StreamBatches(find_shards([trainer_labels]), config, (320, 128), batch_size=3, seed=1)
    return config, stream


def test_streams_walk_their_sequence_and_restart_with_a_reset(trainer_labels):
    config, stream = _stream_batches(trainer_labels, stream_windows=3)
    last, starts, resets = {}, set(), 0
    for k, batch in zip(range(30), stream, strict=False):
        assert batch["frames"].shape[:2] == (3, 2) and batch["stream"].tolist() == [0, 1, 2]
        for b, i in enumerate(batch["stream"].tolist()):
            index = batch["index_cur"][b].tolist()
            assert index[1] == index[0] + 1
            assert not any(is_validation("s", j, config) for j in index)  # never a held-out pair
            if k and not batch["reset"][b]:
                assert index[0] == last[i] + 1  # the next window of the same stream
            else:
                starts.add(index[0])
                resets += bool(k)
            last[i] = index[1]
    assert resets > 0 and len({s % 2 for s in starts}) == 2  # restarts, at both window phases


def test_stream_resume_reproduces_the_batches(trainer_labels):
    _, stream = _stream_batches(trainer_labels, flip=0.5)
    whole = [b for _, b in zip(range(7), stream, strict=False)]
    _, resumed = _stream_batches(trainer_labels, flip=0.5)
    resumed.skip_batches = 4
    for a, b in zip(whole[4:], resumed, strict=False):
        assert torch.equal(a["frames"], b["frames"]) and torch.equal(a["reset"], b["reset"])


def test_stream_state_is_carried_and_reset():
    state = StreamState()
    batch = {"stream": torch.tensor([5, 6]), "reset": torch.tensor([False, False])}
    assert state.take(batch, torch.device("cpu")) == (None, None)
    out = {"hidden": (torch.ones(2, 2, 4), 2 * torch.ones(2, 2, 4)), "next_bias": torch.ones(2, 6)}
    state.put(batch, out)
    S, (h, c) = state.take({"stream": torch.tensor([6, 5]), "reset": torch.tensor([False, True])}, torch.device("cpu"))
    assert h.shape == (2, 2, 4) and h[:, 0].eq(1).all() and h[:, 1].eq(0).all() and S[1].eq(0).all()
    again = StreamState.from_dict(state.to_dict())
    assert set(again.states) == {5, 6}


def test_carried_state_training_resumes_exactly(trainer_labels, tmp_path):
    data = {"window": 2, "workers": 1, "flip": 0.5, "carry_state": True, "stream_windows": 2, "val_fraction": 0.0}
    common = dict(steps=6, checkpoint_every=100, data=data)
    whole = train(from_dict(small_config(trainer_labels, tmp_path / "whole", **common)))
    cut = from_dict(small_config(trainer_labels, tmp_path / "cut", **common))
    rest = train(cut, resume=train(cut, until=3).last)
    a, b = checkpoint.load_model(whole.last)[0], checkpoint.load_model(rest.last)[0]
    assert torch.allclose(params(a), params(b), rtol=0, atol=1e-6)
    assert checkpoint.load(rest.last)["streams"][0]  # the carried states are in the checkpoint


def test_imu_skip_starts_as_the_lstm_and_fits_a_linear_preintegration():
    torch.manual_seed(0)
    plain, skip = LSTMIMU(), LSTMIMU(skip=True)
    skip.load_state_dict(plain.state_dict(), strict=False)
    imu = torch.randn(4, 11, 6)
    torch.testing.assert_close(skip(imu, torch.zeros(4, 6))[0], plain(imu, torch.zeros(4, 6))[0])  # zero at start
    # rotation = A * mean gyro: the skip path alone fits it in a few hundred Adam steps
    A = torch.randn(3, 3) * 0.1
    opt = torch.optim.Adam(skip.parameters(), lr=1e-2)
    for _ in range(300):
        imu = torch.randn(32, 11, 6)
        target = imu[..., 3:].mean(1) @ A.T
        loss = (skip(imu, torch.zeros(32, 6))[0][:, :3] - target).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.2 * target.abs().mean().item()  # within 20 % of the rotation


def test_streams_over_sequences_shorter_than_a_window_fail_with_a_message(trainer_labels):
    from trainer.errors import DataError

    _, stream = _stream_batches(trainer_labels, window=20)  # the fixture sequence has 8 pairs
    with pytest.raises(DataError, match="no stream of 20 consecutive training pairs"):
        next(iter(stream))


def test_constant_speed_scales_with_the_pairs_duration(trainer_labels):
    records = sequence_records([trainer_labels], "s")[:4]
    seconds = (records[0].t_cur_ns - records[0].t_prev_ns) * 1e-9
    nominal = baselines.gyro_constant_speed(records, 0.9)
    half = baselines.gyro_constant_speed(records, 0.9, pair_seconds=2 * seconds)
    np.testing.assert_allclose(np.linalg.norm(nominal[:, :3, 3], axis=1), 0.9)
    np.testing.assert_allclose(np.linalg.norm(half[:, :3, 3], axis=1), 0.45, rtol=1e-3)  # stamps jitter < 0.1 %
    np.testing.assert_allclose(half[:, :3, :3], nominal[:, :3, :3])


def test_teacher_holds_the_last_accepted_motion_over_rejected_pairs(trainer_labels):
    from dataclasses import replace

    records = [replace(r, valid_pair=True) for r in sequence_records([trainer_labels], "s")[:4]]
    broken = np.eye(4)
    broken[:3, 3] = [0.0, 0.0, 11056.0]  # a failed registration the quality gate rejected
    records[2] = replace(records[2], T_prev_cur=broken, valid_pair=False, reject_reason="jump")
    T = baselines.teacher(records)
    np.testing.assert_allclose(T[2], records[1].T_prev_cur)  # the 11 km label never enters the trajectory
    np.testing.assert_allclose(T[[0, 1, 3]], np.stack([records[i].T_prev_cur for i in (0, 1, 3)]))
