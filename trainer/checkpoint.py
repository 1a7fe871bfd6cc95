"""Checkpoints that describe themselves, and partial loading of FlowNetS-style encoder weights.

A checkpoint is one ``torch.save`` dict: format version, model arguments
(``ModelConfig.to_dict``), the full training config, model / optimizer /
scheduler / gradient-scaler states, step, best validation loss and the torch RNG
states (CPU and CUDA), so that resuming continues the
run exactly. It is written to ``<path>.tmp``, synced and renamed, so a crash never
leaves half a checkpoint.
"""

from __future__ import annotations

import logging
import pickle
import re
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn

from labelgen.shards.api import write_atomically
from trainer.errors import CheckpointError
from trainer.models import DeepVIO, ModelConfig

log = logging.getLogger(__name__)
FORMAT = 1
REQUIRED = ("model_config", "model", "train_config")  # what evaluation and resuming need
RESUME = ("optimizer", "scheduler", "scaler", "step", "best_val", "rng", "world")  # and what resuming needs too


def rng_states() -> dict:
    """torch's global generators (dropout). The data stream uses its own seeded generators (trainer.data)."""
    states = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        states["cuda"] = torch.cuda.get_rng_state_all()
    return states


def set_rng_states(states: dict) -> None:
    torch.set_rng_state(states["torch"])
    if "cuda" in states and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(states["cuda"])


def save(path: Path, **state) -> None:
    """Atomically write {format, **state} (tensors moved to CPU by torch.save's own handling) through
    ``<path>.tmp`` (labelgen.shards.api.write_atomically: fsync, rename, fsync the folder), so that after
    a crash or power loss path is the old checkpoint or the new one, whole; a half-written ``.tmp`` left
    by a killed run is overwritten by the next save and never read."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    write_atomically(path, lambda f: torch.save({"format": FORMAT, **state}, f), tmp=tmp)


def load(path: Path, map_location="cpu") -> dict:
    """The checkpoint dict; CheckpointError naming the file when missing, unreadable, unsafe or foreign.

    Read with ``weights_only=True``: a file that holds anything but tensors, numbers, strings, lists
    and dicts (a pickle that would run code) is refused, and nothing in it runs.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint file is missing")
    ckpt = _safe_load(path, map_location, "checkpoint")
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        found = f"keys: {list(ckpt)[:8]}" if isinstance(ckpt, dict) else f"a {type(ckpt).__name__}"
        raise CheckpointError(f"{path}: not a trainer checkpoint of format {FORMAT} ({found})")
    missing = [key for key in REQUIRED if not isinstance(ckpt.get(key), dict)]
    if missing:
        raise CheckpointError(f"{path}: the checkpoint lacks {', '.join(missing)} (expected {', '.join(REQUIRED)})")
    return ckpt


def require_resumable(ckpt: dict, path: Path) -> None:
    """CheckpointError naming what a checkpoint lacks to continue its run (optimizer state, step, RNG, ...)."""
    missing = [key for key in RESUME if key not in ckpt]
    if missing:
        raise CheckpointError(f"{path}: cannot resume from this checkpoint: it lacks {', '.join(missing)}")


def _safe_load(path: Path, map_location, what: str):
    """torch.load with weights_only=True; any failure (a refused object included) -> one-line CheckpointError."""
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:
        if "weights only load failed" not in str(exc).lower():
            raise CheckpointError(f"{path}: cannot read the {what} (UnpicklingError: {_first_line(exc)})") from None
        found = re.search(r"GLOBAL (\S+)", str(exc))
        raise CheckpointError(
            f"{path}: refused to load the {what}: it holds objects other than tensors, numbers, strings, lists "
            f"and dicts ({'found ' + found.group(1) if found else 'unsupported pickle content'}), "
            "which could run code; nothing in it was run"
        ) from None
    except Exception as exc:  # torch raises many types for a corrupt file
        raise CheckpointError(f"{path}: cannot read the {what} ({type(exc).__name__}: {_first_line(exc)})") from None


def whole_message(exc: BaseException, limit: int = 400) -> str:
    """The whole message of exc on one line (torch's load_state_dict puts the tensors it names on the lines
    after its first), cut at limit characters."""
    text = " ".join(str(exc).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _first_line(exc: BaseException) -> str:
    return next((line.strip() for line in str(exc).splitlines() if line.strip()), "")


def load_model(path: Path, map_location="cpu") -> tuple[DeepVIO, dict]:
    """The model a checkpoint describes, with its weights, in eval mode; and the checkpoint dict."""
    ckpt = load(path, map_location)
    model = DeepVIO(ModelConfig.from_dict(ckpt["model_config"]))
    try:
        model.load_state_dict(ckpt["model"])
    except RuntimeError as exc:  # missing, unexpected or mis-shaped tensors
        raise CheckpointError(f"{path}: the weights do not fit the model it describes ({whole_message(exc)})") from None
    return model.eval(), ckpt


# FlowNetS (the common PyTorch port) names its encoder conv1, conv2, conv3, conv3_1, conv4, conv4_1, conv5,
# conv5_1, conv6, conv6_1, each a Sequential whose first module is the convolution. DeepVIO's encoder has
# FlowNetS's layers without conv5_1, so the aliases below map them onto blocks 0..8.
FLOWNETS_ENCODER = ("conv1", "conv2", "conv3", "conv3_1", "conv4", "conv4_1", "conv5", "conv6", "conv6_1")


@dataclass
class PartialLoad:
    """What a partial load did: target names loaded, and source names skipped with the reason."""

    loaded: list[str] = field(default_factory=list)
    skipped: dict[str, str] = field(default_factory=dict)

    def summary(self) -> str:
        lines = [f"loaded {len(self.loaded)} tensors, skipped {len(self.skipped)}"]
        lines += [f"  skipped {k}: {why}" for k, why in sorted(self.skipped.items())]
        return "\n".join(lines)


def load_encoder_weights(model: nn.Module, path: Path) -> PartialLoad:
    """Copy tensors of a FlowNetS-style (or DeepVIO) state dict into ``model.cnn_flow`` where name and shape match.

    Accepts a bare state dict or one under 'state_dict' / 'model'; strips 'module.' prefixes. A source
    name matches a target exactly (``cnn_flow.encoder.blocks.0.0.weight``), without the 'cnn_flow.'
    prefix, or through the FlowNetS aliases (``conv1.0.weight`` -> block 0's convolution).
    """
    source = _state_dict(path)
    target = model.cnn_flow.state_dict()
    report, updates = PartialLoad(), {}
    for name, tensor in source.items():
        key = _target_name(name, target)
        if key is None:
            report.skipped[name] = "no parameter of that name"
        elif tuple(target[key].shape) != tuple(tensor.shape):
            report.skipped[name] = f"shape {tuple(tensor.shape)}, {key} is {tuple(target[key].shape)}"
        else:
            updates[key] = tensor.to(target[key].dtype)
            report.loaded.append(key)
    model.cnn_flow.load_state_dict({**target, **updates})
    log.info("encoder weights from %s: %s", path, report.summary())
    return report


def _state_dict(path: Path) -> dict[str, torch.Tensor]:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: encoder weights file is missing")
    data = _safe_load(path, "cpu", "encoder weights")
    for key in ("state_dict", "model"):
        if isinstance(data, dict) and isinstance(data.get(key), dict):
            data = data[key]
    if not isinstance(data, dict) or not all(isinstance(v, torch.Tensor) for v in data.values()):
        raise CheckpointError(f"{path}: expected a state dict of tensors")
    return {k.removeprefix("module."): v for k, v in data.items()}


def _target_name(name: str, target: dict) -> str | None:
    for candidate in (name, name.removeprefix("cnn_flow.")):
        if candidate in target:
            return candidate
    layer, _, rest = name.partition(".")
    if layer in FLOWNETS_ENCODER and rest.startswith("0."):  # the convolution of a FlowNetS block
        key = f"encoder.blocks.{FLOWNETS_ENCODER.index(layer)}.0.{rest[2:]}"
        return key if key in target else None
    return None
