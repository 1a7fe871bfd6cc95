"""Checkpoints: partial FlowNetS encoder weights, a corrupt file named."""

from __future__ import annotations

import pytest
import torch

from trainer import checkpoint
from trainer.config import from_dict
from trainer.errors import CheckpointError
from trainer.models import DeepVIO


def test_flownets_encoder_weights_load_partially(tmp_path):
    cfg = from_dict({"preset": "small"})
    model = DeepVIO(cfg.model)
    conv1 = model.cnn_flow.encoder.blocks[0][0].weight
    source = {
        "module.conv1.0.weight": torch.randn_like(conv1),  # FlowNetS name, same shape: loads
        "conv2.0.weight": torch.randn(7, 7, 3, 3),  # wrong shape: skipped with the reason
        "deconv5.0.weight": torch.randn(2, 2),  # no such parameter: skipped
    }
    torch.save({"state_dict": source}, tmp_path / "flownets.pth")
    report = checkpoint.load_encoder_weights(model, tmp_path / "flownets.pth")
    assert report.loaded == ["encoder.blocks.0.0.weight"]
    assert set(report.skipped) == {"conv2.0.weight", "deconv5.0.weight"} and "shape" in report.skipped["conv2.0.weight"]
    assert torch.equal(model.cnn_flow.encoder.blocks[0][0].weight, source["module.conv1.0.weight"])
    with pytest.raises(CheckpointError, match="missing"):
        checkpoint.load_encoder_weights(model, tmp_path / "none.pth")


def test_a_corrupt_checkpoint_is_named(tmp_path):
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="bad.pt"):
        checkpoint.load(tmp_path / "bad.pt")
