"""Training: overfitting, exact resume, logs and checkpoints, bf16, VO-F without IMU, torchrun, the CLI."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader
from training import params, small_config

from labelgen.shards import find_shards, iter_records, write_shard
from trainer import checkpoint
from trainer.config import from_dict
from trainer.data import ShardWindows, check_shards
from trainer.errors import DataError
from trainer.losses import deepvio_loss
from trainer.models import DeepVIO
from trainer.stats import training_statistics
from trainer.train import train


def eval_terms(model: DeepVIO, batch: dict) -> dict[str, float]:
    model.eval()
    with torch.no_grad():
        out = model(batch["frames"], batch["imu"])
        terms = deepvio_loss(out, batch["flow"], batch["flow_valid"], batch["se3"], batch["valid_pair"])
    return {k: float(v) for k, v in terms.items()}


def test_overfitting_eight_pairs_cuts_pose_loss_by_40_and_epe_by_half(trainer_labels, tmp_path):
    """Against the model train() starts from (its statistics set, the skip path started by least squares):
    150 steps take the pose loss from 0.0269 to 0.0141 and the finest EPE from 9.9 to 0.80 px."""
    cfg = from_dict(
        small_config(
            trainer_labels,
            tmp_path,
            batch_size=8,
            steps=150,
            lr=2e-3,
            schedule="constant",
            log_every=50,
            data={"window": 1},
        )
    )
    shards = find_shards(cfg.labels)
    windows = ShardWindows(shards, cfg.data, (cfg.model.width, cfg.model.height), split="all", shuffle=False)
    batch = next(iter(DataLoader(windows, batch_size=8)))
    assert batch["frames"].shape[:2] == (8, 1)
    torch.manual_seed(cfg.seed)  # train() builds its model from the same seed, with the statistics set
    start = DeepVIO(cfg.model)
    stats = training_statistics(shards, cfg.data.flip)
    start.set_statistics(
        stats.imu_mean, stats.imu_std, stats.se3_mean, stats.se3_std, stats.preintegration, stats.pair_intervals
    )
    before = eval_terms(start, batch)
    result = train(cfg)
    after = eval_terms(checkpoint.load_model(result.last)[0], batch)
    finest = f"flow_{cfg.model.height // 4}x{cfg.model.width // 4}"
    pose = lambda t: t["imu"] + t["vio"]  # noqa: E731
    assert pose(after) < 0.6 * pose(before), (before, after)
    assert after[finest] < 0.5 * before[finest], (before, after)


def test_resume_continues_exactly(trainer_labels, tmp_path):
    # dropout, flips, jitter and two loader workers: every random source has to be restored
    common = dict(steps=7, checkpoint_every=100, data={"window": 2, "workers": 2, "flip": 0.5, "jitter": 0.2})
    whole = train(from_dict(small_config(trainer_labels, tmp_path / "whole", **common)))
    cut = from_dict(small_config(trainer_labels, tmp_path / "cut", **common))
    first = train(cut, until=3)
    assert first.steps == 3
    rest = train(cut, resume=first.last)
    assert rest.steps == 7
    a, b = checkpoint.load_model(whole.last)[0], checkpoint.load_model(rest.last)[0]
    assert torch.allclose(params(a), params(b), rtol=0, atol=1e-6)
    ck = checkpoint.load(rest.last)
    assert ck["step"] == 7 and ck["train_config"]["steps"] == 7 and "optimizer" in ck and "scheduler" in ck


def test_training_writes_logs_checkpoints_and_keeps_the_best(trainer_labels, tmp_path):
    cfg = from_dict(small_config(trainer_labels, tmp_path, val_every=2, data={"val_fraction": 0.5, "val_block": 1}))
    result = train(cfg)
    assert result.best is not None and np.isfinite(result.best_val)
    for name in ("config.json", "metrics.csv", "last.pt", "best.pt"):
        assert (tmp_path / name).is_file(), name
    assert any((tmp_path / "tb").iterdir())
    rows = (tmp_path / "metrics.csv").read_text().splitlines()
    splits = {row.split(",")[1] for row in rows[1:]}
    names = {row.split(",")[2] for row in rows[1:]}
    assert splits == {"train", "val"} and {"flow", "imu", "vio", "total", "lr", "grad_norm"} <= names
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(tmp_path / "tb"), size_guidance={"images": 0})
    events.Reload()
    assert events.Tags()["graph"]  # traced once, on the small preset
    assert "GraphView/DeepVIO" in str(events.Graph())
    images = events.Images("val/trajectory")  # at every validation: the windows' chained VIO against labels
    assert [i.step for i in images] == [2, 4] and images[0].width > 100


def test_a_model_that_does_not_trace_is_a_warning_and_training_goes_on(trainer_labels, tmp_path, monkeypatch, caplog):
    def fails(*args, **kwargs):
        raise RuntimeError("cannot trace this")

    monkeypatch.setattr(torch.jit, "trace", fails)
    with caplog.at_level("WARNING", logger="trainer.train_log"):
        result = train(from_dict(small_config(trainer_labels, tmp_path, steps=2)))
    assert result.steps == 2
    (warning,) = [r.getMessage() for r in caplog.records if r.name == "trainer.train_log"]
    assert "graph is not in TensorBoard" in warning and "RuntimeError: cannot trace this" in warning


def test_bf16_autocast_step_on_cpu(trainer_labels, tmp_path):
    config = from_dict(small_config(trainer_labels, tmp_path, steps=2, precision="bf16"))
    result = train(config)  # LSTM-IMU runs in fp32 inside autocast: oneDNN has no bf16 LSTM on many CPUs
    assert all(np.isfinite(v) for v in result.train.values())
    assert result.best == tmp_path / "best.pt" and not np.isfinite(result.best_val)  # no validation: the last


def test_vio_on_shards_without_imu_is_a_clear_error_and_vo_f_trains(trainer_labels, tmp_path):
    folder = tmp_path / "noimu"
    folder.mkdir()
    src = find_shards([trainer_labels])[0]
    from labelgen.shards import read_info

    info = read_info(src)
    none = dict(imu_t_ns=None, imu_gyro=None, imu_accel=None, imu_valid=None, T_cam_imu=None)
    records = [dataclasses.replace(r, **none) for r in iter_records(src)]
    write_shard(folder / src.name, records, info)
    with pytest.raises(DataError, match="has no IMU; VIO needs it"):
        check_shards(find_shards([folder]), use_imu=True, in_channels=2)
    vo_f = small_config(folder, tmp_path / "run", steps=1)
    vo_f["model"] = {"in_channels": 2, "use_imu": False, "status_update": False}
    assert train(from_dict(vo_f)).steps == 1


SCRIPTS = Path(__file__).parent.parent / "scripts"


def torchrun(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """Two CPU processes (gloo), one thread each, through torch's own launcher (the torchrun console script)."""
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", *args]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    result = subprocess.run(command, capture_output=True, text=True, timeout=timeout, env=env)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return result


def test_torchrun_averaged_gradients_equal_one_process_on_the_combined_batch(tmp_path):
    torchrun(str(SCRIPTS / "ddp_gradients.py"), str(tmp_path / "grads.json"))
    result = json.loads((tmp_path / "grads.json").read_text())
    assert result["world"] == 2
    diff64, _ = result["torch.float64"]
    diff32, largest = result["torch.float32"]
    assert diff64 < 1e-5  # in float64 the two agree to ~1e-14
    assert diff32 < 1e-5 * largest  # float32: summation order alone moves the last digits


def test_torchrun_trains_two_processes_on_their_shares(trainer_labels, tmp_path):
    config = tmp_path / "ddp.yaml"
    config.write_text(json.dumps(small_config(trainer_labels, tmp_path / "run", steps=2, batch_size=1)))
    torchrun("-m", "trainer.cli", "train", "--config", str(config))
    ckpt = checkpoint.load(tmp_path / "run" / "last.pt")
    assert ckpt["world"] == 2 and ckpt["step"] == 2 and len(ckpt["rng"]) == 2


def test_cli_trains_and_resumes(trainer_labels, tmp_path, caplog):
    from click.testing import CliRunner

    from trainer.cli import main

    config = tmp_path / "run.yaml"
    config.write_text(json.dumps(small_config(trainer_labels, tmp_path / "run", steps=3)))
    runner = CliRunner()
    first = runner.invoke(main, ["train", "--config", str(config), "--until", "2", "--workers", "0"])
    assert first.exit_code == 0, first.output
    assert not [r for r in caplog.records if r.getMessage().startswith("training statistics: {")]  # -v only
    rest = runner.invoke(main, ["train", "-v", "--resume", str(tmp_path / "run" / "last.pt")])
    assert [r.levelname for r in caplog.records if r.getMessage().startswith("training statistics: {")] == ["DEBUG"]
    assert rest.exit_code == 0 and "trained 3 steps" in rest.output, rest.output
    assert "no validation windows (best " in rest.output and "inf" not in rest.output
    bad = runner.invoke(main, ["train", "--config", str(config), "--set", "model.in_channels=6"])
    assert bad.exit_code == 1 and "grey images" in bad.output


def test_in_channels_follow_the_shards_unless_set_and_the_checkpoint_records_them(trainer_labels, tmp_path):
    """The default model.in_channels (0) becomes the shards' 2 (grey); an explicit 6 is still refused."""
    cfg = small_config(trainer_labels, tmp_path / "auto", steps=1)
    cfg["model"] = {}
    result = train(from_dict(cfg))
    ckpt = checkpoint.load(result.last)
    assert ckpt["model_config"]["in_channels"] == 2 and ckpt["train_config"]["model"]["in_channels"] == 2
    assert json.loads((tmp_path / "auto" / "config.json").read_text())["model"]["in_channels"] == 2
    assert checkpoint.load_model(result.last)[0].config.in_channels == 2
    assert train(from_dict(cfg), resume=result.last).steps == 1  # resumes with the recorded channels
    cfg["model"] = {"in_channels": 6}
    with pytest.raises(DataError, match="grey images .* set model.in_channels=2"):
        train(from_dict(cfg))


def test_auto_settings_resolve_for_the_device():
    from trainer.device import resolve_precision, resolve_workers

    cpu = torch.device("cpu")
    assert from_dict({}).precision == "auto" and from_dict({}).data.workers == -1
    assert resolve_precision("auto", cpu) == "fp32" and resolve_precision("bf16", cpu) == "bf16"
    assert resolve_workers(-1, cpu) == 2 and resolve_workers(0, cpu) == 0
    if torch.cuda.is_available():
        expected = "bf16" if torch.cuda.is_bf16_supported() else "fp32"
        assert resolve_precision("auto", torch.device("cuda")) == expected
        assert 1 <= resolve_workers(-1, torch.device("cuda")) <= 16


def test_a_long_cpu_run_says_how_long_it_takes_and_names_the_alternatives(trainer_labels, tmp_path, caplog):
    """After its first steps a CPU run longer than an hour warns with its length and the faster ways."""
    from trainer.train_log import forecast

    text = forecast(29200, 41.0, torch.device("cpu"), "paper")
    assert "29200 steps left at 41 s per step: this run takes about 14 days more here" in text
    assert "A CUDA GPU" in text and "--device cuda" in text and "--config demo" in text
    assert "--set preset=small" in text
    assert "--config demo" not in forecast(100, 1.0, torch.device("cpu"), "paper")  # under an hour: no advice
    cfg = small_config(trainer_labels, tmp_path / "long", steps=10**6, log_every=10**6)
    caplog.clear()
    with caplog.at_level("INFO", logger="trainer"):
        result = train(from_dict(cfg), until=5)
    assert result.steps == 5
    warned = [r.getMessage() for r in caplog.records if "this run takes about" in r.getMessage()]
    assert len(warned) == 1 and "steps left at" in warned[0] and "--config demo" in warned[0], warned
