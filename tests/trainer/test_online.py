"""Online evaluation: what the model's trajectory may depend on, the status S against the true bias,
IMU gaps, and checkpoints compared with each other."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from trainer.bias import BiasTruth, bias_tracking, find_bias_truth, read_bias_truth
from trainer.data import DataConfig
from trainer.errors import DataError
from trainer.evaluate import run_model, sequence_records
from trainer.models import DeepVIO, ModelConfig
from trainer.report import comparisons
from trainer.stats import training_statistics


@pytest.fixture(scope="module")
def model_and_records(trainer_labels):
    """An untrained VIO-U with the training statistics set (as train() builds it), and the fixture's pairs."""
    from labelgen.shards import find_shards

    stats = training_statistics(find_shards([trainer_labels]))
    torch.manual_seed(0)
    model = DeepVIO(ModelConfig.small(in_channels=2))
    model.set_statistics(
        stats.imu_mean, stats.imu_std, stats.se3_mean, stats.se3_std, stats.preintegration, stats.pair_intervals
    )
    return model, sequence_records([trainer_labels], "s")


def scrambled(record, rng: np.random.Generator):
    """The record with every supervision and evaluation field replaced by noise of the same shape."""

    def noise(a):
        return rng.normal(size=np.shape(a)).astype(np.asarray(a).dtype)

    T = np.eye(4) + np.pad(noise(np.zeros((3, 4))), ((0, 1), (0, 0)))
    return dataclasses.replace(
        record,
        T_prev_cur=T,
        se3=noise(record.se3),
        gt_T_prev_cur=T,
        flow=noise(record.flow),
        valid=~record.valid,
        valid_pair=not record.valid_pair,
    )


def test_the_vio_trajectory_depends_on_images_and_imu_only(model_and_records):
    model, records = model_and_records
    rng = np.random.default_rng(0)
    clean = run_model(model, records, DataConfig(), torch.device("cpu"))
    leaked = run_model(model, [scrambled(r, rng) for r in records], DataConfig(), torch.device("cpu"))
    assert np.array_equal(clean.vio, leaked.vio) and np.array_equal(clean.status, leaked.status)
    # the test can fail: the same scrambling of an input the model reads moves its output
    moved = [dataclasses.replace(r, imu_gyro=r.imu_gyro + 0.01) for r in records]
    assert not np.array_equal(clean.vio, run_model(model, moved, DataConfig(), torch.device("cpu")).vio)


def test_the_status_is_carried_over_the_whole_sequence_by_default(model_and_records):
    model, records = model_and_records
    online = run_model(model, records, DataConfig(), torch.device("cpu"))
    assert online.status.shape == (len(records), 6) and not np.allclose(online.status[-1], 0)
    restarted = run_model(model, records, DataConfig(), torch.device("cpu"), reset_every=2)
    assert np.array_equal(restarted.status[2], np.zeros(6)) and not np.array_equal(online.vio, restarted.vio)


def test_an_imu_gap_is_read_as_the_mean_reading_and_leaves_the_status_alone(model_and_records):
    model, records = model_and_records
    gap = dataclasses.replace(records[3], imu_valid=False)
    gapped = [*records[:3], gap, *records[4:]]
    run = run_model(model, gapped, DataConfig(), torch.device("cpu"))
    assert np.isfinite(run.vio).all() and np.isfinite(run.status).all()
    np.testing.assert_array_equal(run.status[4], run.status[3])  # no update from a pair without readings
    imu = torch.full((1, 1, 11, 6), float("nan"))
    mean = model.imu_net.imu_mean.expand(1, 11, 6)[None]
    out_gap = model.imu_net(imu[:, 0], torch.zeros(1, 6))[0]
    out_mean = model.imu_net(mean[:, 0], torch.zeros(1, 6))[0]
    torch.testing.assert_close(out_gap, out_mean)


def test_the_skip_path_subtracts_the_status_as_a_bias(model_and_records):
    model, _ = model_and_records
    net = model.imu_net

    def skip(readings: torch.Tensor, S: torch.Tensor) -> torch.Tensor:  # the path on [reading, S], as forward
        state = (S / net.imu_std)[:, None].expand_as(readings)
        return net.skip(torch.cat([(readings - net.imu_mean) / net.imu_std, state], -1).mean(1))

    imu = net.imu_mean + torch.randn(3, 11, 6) * net.imu_std
    S = torch.tensor([[0.05, -0.03, 0.04, 0.002, -0.001, 0.0015]]).expand(3, 6)
    torch.testing.assert_close(skip(imu, S), skip(imu - S[:, None], torch.zeros(3, 6)), atol=1e-4, rtol=1e-4)
    assert not torch.allclose(skip(imu, S), skip(imu, torch.zeros(3, 6)), atol=1e-4, rtol=1e-4)


def test_bias_tracking_reads_the_truth_and_reports_the_error_at_10_and_30_s(tmp_path):
    t = np.arange(0, 40_000_000_001, 10_000_000)  # 40 s at 100 Hz
    b_g, b_a = np.tile([0.002, -0.001, 0.0015], (len(t), 1)), np.tile([0.05, -0.03, 0.04], (len(t), 1))
    table = np.column_stack([t, np.zeros((len(t), 10)), b_g, b_a])
    (tmp_path / "s" / "truth").mkdir(parents=True)
    (tmp_path / "s" / "meta.json").write_text("{}")
    np.savetxt(tmp_path / "s" / "truth" / "imu_state.csv", table, delimiter=",")
    truth = find_bias_truth([tmp_path], "s")
    assert isinstance(truth, BiasTruth) and find_bias_truth([tmp_path], "other") is None
    pairs = t[::10][:-1]  # 10 Hz pair starts
    status = np.zeros((len(pairs), 6))
    status[:, 3:] = b_g[0] * np.minimum(1, (pairs - pairs[0]) * 1e-9 / 20)[:, None]  # reaches the truth at 20 s
    checks = bias_tracking(pairs, status, truth)["checks"]
    assert checks["10s"]["gyro_relative"] == pytest.approx(0.5, abs=0.01)
    assert checks["30s"]["gyro_relative"] == pytest.approx(0.0, abs=1e-9)
    np.savetxt(tmp_path / "s" / "truth" / "imu_state.csv", table[:, :5], delimiter=",")
    with pytest.raises(DataError, match="imu_state.csv: expected finite rows of 17 columns"):
        read_bias_truth(tmp_path / "s")


def test_another_checkpoint_can_be_the_baseline():
    def row(t_rel: float) -> dict:
        return {"mean": {"t_rel": t_rel}}

    tables = {"VIO-U": {"deepvio": row(3.0), "lstm-imu": row(5.0)}, "IMU-only": {"deepvio": row(4.0)}}
    rows = comparisons(tables, ["lstm-imu", "IMU-only"])
    assert rows == [("VIO-U", "lstm-imu", 3.0, 5.0, True), ("VIO-U", "IMU-only", 3.0, 4.0, True)]
    tables["IMU-only"]["deepvio"] = row(2.0)
    assert not comparisons(tables, ["IMU-only"])[0][-1]
    with pytest.raises(ValueError, match="no baseline 'nothing'"):
        comparisons(tables, ["nothing"])


def test_an_imu_gap_perturbation_marks_the_pairs_it_covers(model_and_records):
    from trainer.perturb import apply_perturbations, parse_perturbations

    model, records = model_and_records
    gapped, report = apply_perturbations(records, parse_perturbations("imu-gap=0.25s"), seed=0)
    middle = (records[0].t_prev_ns + records[-1].t_cur_ns) / 2
    covered = [abs((r.t_prev_ns + r.t_cur_ns) / 2 - middle) < 0.125e9 + (r.t_cur_ns - r.t_prev_ns) / 2 for r in records]
    assert [not r.imu_valid for r in gapped] == covered and report.imu_pairs_gapped == sum(covered) >= 2
    assert "IMU gap over" in report.summary() and parse_perturbations("imu-gap=1")[0].label == "IMU-G:1s"
    assert np.isfinite(run_model(model, gapped, DataConfig(), torch.device("cpu")).vio).all()
    with pytest.raises(ValueError, match="imu-gap takes seconds > 0"):
        parse_perturbations("imu-gap=0")
