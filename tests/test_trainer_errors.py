"""The trainer refuses what would run code or train on garbage, and says so in one line.

Checkpoints that carry a pickle payload, checkpoints without their model, non-finite settings,
a loss that turns NaN, labels that labelgen rejected throughout, broken --set values, devices
this machine does not have.
"""

from __future__ import annotations

import json
import os
import pickle
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from trainer import checkpoint
from trainer.cli import main
from trainer.config import from_dict
from trainer.errors import CheckpointError
from trainer.train import train


def small_config(labels, out, **top) -> dict:
    base = dict(labels=[str(labels)], sequences="", out=str(out), preset="small", model={"in_channels": 2})
    base |= dict(batch_size=2, steps=2, log_every=1, data={"window": 2, "workers": 0, "val_fraction": 0.0})
    return {**base, **top}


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


def one_line_error(result) -> str:
    assert result.exit_code != 0, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.output, result.output
    return lines[0]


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
