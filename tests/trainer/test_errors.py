"""The trainer refuses what would run code or train on garbage, and says so in one line.

Checkpoints that carry a pickle payload, checkpoints without their model, non-finite settings,
a loss that turns NaN, labels that labelgen rejected throughout, broken --set values, devices
this machine does not have.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from helpers import one_line_error
from training import small_config

from labelgen.errors import ConfigError
from labelgen.shards import find_shards, iter_records, read_info, write_shard
from trainer import checkpoint
from trainer import train as train_module
from trainer.cli import main
from trainer.config import from_dict
from trainer.errors import CheckpointError, DataError, DivergedError
from trainer.guard import check_finite_loss
from trainer.train import train


class Payload:
    """Unpickling this runs ``touch <marker>``: what a crafted checkpoint would do."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.fixture
def evil(tmp_path) -> tuple[Path, Path]:
    """A torch.save checkpoint whose model entry runs a shell command when unpickled, and its marker."""
    marker = tmp_path / "payload-ran"
    path = tmp_path / "evil.pt"
    torch.save({"format": checkpoint.FORMAT, "model_config": {}, "model": Payload(marker), "train_config": {}}, path)
    return path, marker


# the bare pickle below is protocol 4 (pickle.dumps' default): torch warns about that before refusing it
@pytest.mark.filterwarnings("ignore:Detected pickle protocol 4:UserWarning")
def test_a_checkpoint_with_a_payload_is_refused_and_runs_nothing(evil):
    path, marker = evil
    with pytest.raises(CheckpointError, match="refused to load the checkpoint.*os.system|refused.*posix.system"):
        checkpoint.load(path)
    raw = path.with_name("raw.pt")
    raw.write_bytes(pickle.dumps(Payload(marker)))  # a bare pickle, not even torch's zip format
    with pytest.raises(CheckpointError, match="raw.pt"):
        checkpoint.load(raw)
    assert not marker.exists()


def test_every_cli_path_refuses_a_payload(evil, trainer_labels, tmp_path):
    path, marker = evil
    runner = CliRunner()
    evaluation = runner.invoke(
        main, ["eval", "--ckpt", f"X={path}", "--labels", str(trainer_labels), "--seq", "s", "--out", str(tmp_path)]
    )
    assert "refused to load" in one_line_error(evaluation)
    resume = runner.invoke(main, ["train", "--resume", str(path)])
    assert "refused to load" in one_line_error(resume)
    config = tmp_path / "run.yaml"
    config.write_text(json.dumps(small_config(trainer_labels, tmp_path / "run")))
    encoder = runner.invoke(main, ["train", "--config", str(config), "--set", f"init_encoder={path}"])
    assert "refused to load the encoder weights" in one_line_error(encoder)
    assert not marker.exists()


def test_own_checkpoints_load_safely_and_incomplete_ones_are_named(trainer_labels, tmp_path):
    result = train(from_dict(small_config(trainer_labels, tmp_path / "run")))
    ckpt = torch.load(result.last, weights_only=True)  # the format stays within plain types
    model, _ = checkpoint.load_model(result.last)
    assert model.config.in_channels == 2
    for key in ("model", "train_config"):
        broken = tmp_path / f"no_{key}.pt"
        torch.save({k: v for k, v in ckpt.items() if k != key}, broken)
        with pytest.raises(CheckpointError, match=f"no_{key}.pt: the checkpoint lacks {key}"):
            checkpoint.load(broken)
        run = CliRunner().invoke(main, ["train", "--resume", str(broken)])
        assert f"lacks {key}" in one_line_error(run)
    weights_only = tmp_path / "weights_only.pt"
    torch.save({k: v for k, v in ckpt.items() if k not in ("optimizer", "rng")}, weights_only)
    assert checkpoint.load_model(weights_only)[0].config.in_channels == 2  # enough to evaluate
    run = CliRunner().invoke(main, ["train", "--resume", str(weights_only)])
    assert "cannot resume from this checkpoint: it lacks optimizer, rng" in one_line_error(run)


@pytest.mark.parametrize("setting", ["lr=.inf", "lr=.nan", "loss.beta_vio=.nan", "lr_min=-.inf"])
def test_non_finite_settings_are_refused(trainer_labels, tmp_path, setting):
    key = setting.split("=")[0]
    with pytest.raises(ConfigError, match="lr: expected a finite number, found inf"):
        from_dict(small_config(trainer_labels, tmp_path, lr=float("inf")))
    config = tmp_path / "run.yaml"
    config.write_text(json.dumps(small_config(trainer_labels, tmp_path / "run")))
    run = CliRunner().invoke(main, ["train", "--config", str(config), "--set", setting])
    assert f"{key}: expected a finite number" in one_line_error(run)
    assert not (tmp_path / "run" / "last.pt").exists()


def test_a_nan_loss_stops_the_run_and_keeps_the_last_good_checkpoint(trainer_labels, tmp_path, monkeypatch):
    calls = {"n": 0}
    real = train_module.deepvio_loss

    def poisoned(*args, **kwargs):  # the third training step's loss is NaN
        terms = real(*args, **kwargs)
        calls["n"] += 1
        return {k: v * float("nan") for k, v in terms.items()} if calls["n"] == 3 else terms

    monkeypatch.setattr(train_module, "deepvio_loss", poisoned)
    cfg = from_dict(small_config(trainer_labels, tmp_path, steps=5, checkpoint_every=1))
    with pytest.raises(DivergedError, match=r"step 3: the loss is not finite \(.*total nan.*last.pt") as info:
        train(cfg)
    assert "\n" not in str(info.value)
    ckpt = checkpoint.load(tmp_path / "last.pt")
    assert ckpt["step"] == 2
    assert all(torch.isfinite(t).all() for t in ckpt["model"].values())


def test_finite_loss_guard_ignores_the_gradient_norm_only_when_asked(tmp_path):
    check_finite_loss({"total": 1.0, "grad_norm": float("inf")}, 7, tmp_path / "last.pt", with_grad_norm=False)
    with pytest.raises(DivergedError, match=r"step 7: .*grad_norm inf.*none \(no checkpoint was written yet\)"):
        check_finite_loss({"total": 1.0, "grad_norm": float("inf")}, 7, tmp_path / "last.pt")


def test_labels_with_every_pair_rejected_are_refused(trainer_labels, tmp_path):
    out = tmp_path / "rejected"
    out.mkdir()
    for shard in find_shards([trainer_labels]):
        records = [
            dataclasses.replace(r, valid_pair=False, reject_reason="too few points", valid=np.zeros_like(r.valid))
            for r in iter_records(shard)
        ]
        write_shard(out / shard.name, records, read_info(shard))
    with pytest.raises(DataError, match=r"0 of 8 label pairs are valid and 0 flow pixels .*too few points x8"):
        train(from_dict(small_config(out, tmp_path / "run")))
    listed = tmp_path / "listed"  # the same figures from a manifest's statistics
    shutil.copytree(trainer_labels, listed)
    manifest = json.loads((listed / "manifest.json").read_text())
    for entry in manifest["shards"].values():
        entry["stats"] |= {"rejected": {"too few": entry["stats"]["pairs"]}, "coverage_sum": 0.0}
    (listed / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DataError, match="0 of 8 label pairs are valid"):
        train(from_dict(small_config(listed, tmp_path / "run")))


def test_shards_not_in_the_manifest_are_not_trained_on(trainer_labels, tmp_path):
    labels = tmp_path / "labels"
    shutil.copytree(trainer_labels, labels)
    first = sorted(labels.glob("*.mcap"))[0]
    shutil.copyfile(first, labels / "s_999999-999999.mcap")  # e.g. written by a run killed before listing it
    assert [p.name for p in find_shards([labels])] == sorted(p.name for p in trainer_labels.glob("*.mcap"))


@pytest.mark.parametrize(
    ("setting", "message"), [("lr=[1,", "not valid YAML"), ("model=5", "model: expected a table of settings")]
)
def test_broken_set_values_are_one_line(trainer_labels, tmp_path, setting, message):
    config = tmp_path / "run.yaml"
    config.write_text(json.dumps(small_config(trainer_labels, tmp_path / "run")))
    run = CliRunner().invoke(main, ["train", "--config", str(config), "--set", setting])
    assert run.exit_code != 0 and message in run.output and "Traceback" not in run.output, run.output


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_a_device_this_machine_lacks_is_one_line(trainer_labels, tmp_path):
    config = tmp_path / "run.yaml"
    config.write_text(json.dumps(small_config(trainer_labels, tmp_path / "run")))
    run = CliRunner().invoke(main, ["train", "--config", str(config), "--device", "cuda"])
    assert "device cuda asked for, but this torch build sees no CUDA device" in one_line_error(run)
    fp16 = CliRunner().invoke(main, ["train", "--config", str(config), "--device", "cpu", "--precision", "fp16"])
    assert "precision fp16 needs CUDA" in one_line_error(fp16)


def _halved(labels: Path, out: Path) -> Path:
    """The label folder's shards at half the resolution (another labelgen --width/--height), no manifest."""
    out.mkdir()
    for shard in find_shards([labels]):
        info = read_info(shard)
        w, h = (s // 2 for s in info.calibration["training_size"])
        records = [
            dataclasses.replace(
                r, flow=np.ascontiguousarray(r.flow[::2, ::2]), valid=np.ascontiguousarray(r.valid[::2, ::2]),
                dynamic=np.ascontiguousarray(r.dynamic[::2, ::2]),
                image_prev=np.ascontiguousarray(r.image_prev[::2, ::2]),
                image_cur=np.ascontiguousarray(r.image_cur[::2, ::2]),
            )
            for r in iter_records(shard)
        ]  # fmt: skip
        calibration = info.calibration | {"training_size": [w, h]}
        write_shard(out / f"half_{shard.name}", records, dataclasses.replace(info, calibration=calibration))
    return out


def test_label_folders_of_two_resolutions_fail_before_the_first_step(trainer_labels, tmp_path):
    half = _halved(trainer_labels, tmp_path / "half")
    config = tmp_path / "run.yaml"
    config.write_text(json.dumps(small_config(trainer_labels, tmp_path / "run")))
    run = CliRunner().invoke(
        main, ["train", "--config", str(config), "--labels", str(trainer_labels), "--labels", str(half)]
    )
    line = one_line_error(run)
    assert "half_" in line and "labels at width, height [160, 64] px" in line and "[320, 128] px" in line, line
    assert "one run trains on labels of one resolution" in line
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(
    ("setting", "message"),
    [("weight_decay=-1", "weight_decay >= 0 and threads >= 0"), ("threads=-3", "found 0.0, -3")],
)
def test_negative_weight_decay_and_threads_are_one_line(trainer_labels, tmp_path, setting, message):
    config = tmp_path / "run.yaml"
    config.write_text(json.dumps(small_config(trainer_labels, tmp_path / "run")))
    run = CliRunner().invoke(main, ["train", "--config", str(config), "--set", setting])
    assert message in one_line_error(run)
    assert not (tmp_path / "run").exists()


def test_a_config_whose_top_level_is_a_list_is_one_line(tmp_path):
    config = tmp_path / "run.yaml"
    config.write_text("- lr: 0.1\n- steps: 4\n")
    run = CliRunner().invoke(main, ["train", "--config", str(config)])
    assert f"{config}: expected a table of settings (key: value lines) at the top, found a list" in one_line_error(run)


def test_weights_that_do_not_fit_name_the_tensors(trainer_labels, tmp_path):
    result = train(from_dict(small_config(trainer_labels, tmp_path / "run", steps=1)))
    ckpt = torch.load(result.last, weights_only=True)
    name = next(k for k, v in ckpt["model"].items() if v.ndim == 4)
    ckpt["model"][name] = ckpt["model"][name][:1]
    broken = tmp_path / "broken.pt"
    torch.save(ckpt, broken)
    with pytest.raises(CheckpointError, match=f"size mismatch for {name}: copying a param with shape") as info:
        checkpoint.load_model(broken)
    assert "\n" not in str(info.value)
    resume = CliRunner().invoke(main, ["train", "--resume", str(broken)])
    assert "cannot resume, the saved state does not fit this run (Error(s) in loading state_dict" in one_line_error(
        resume
    )


def test_a_run_that_fails_before_its_first_checkpoint_leaves_no_run_folder(trainer_labels, tmp_path, monkeypatch):
    def poisoned(*args, **kwargs):
        raise DivergedError("step 1: the loss is not finite")

    monkeypatch.setattr(train_module, "optimise", poisoned)
    with pytest.raises(DivergedError):
        train(from_dict(small_config(trainer_labels, tmp_path / "new")))
    assert not (tmp_path / "new").exists()
    mine = tmp_path / "mine"  # a folder that was there: only what the run wrote goes
    mine.mkdir()
    (mine / "notes.txt").write_text("kept")
    with pytest.raises(DivergedError):
        train(from_dict(small_config(trainer_labels, mine)))
    assert sorted(p.name for p in mine.iterdir()) == ["notes.txt"]
