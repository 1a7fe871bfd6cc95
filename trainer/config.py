"""The training configuration tree: dataclasses with defaults in code (the paper's KITTI set-up), files on top.

``load_train_config(path, overrides)`` reads YAML or TOML, applies dotted
overrides (``{"model.use_imu": False}``) and validates once; unknown keys and
badly typed values raise ConfigError naming the key (labelgen.core.configtree).
``preset: small`` starts the model from ``ModelConfig.small()``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

from labelgen.core import configtree
from labelgen.core.configtree import build, set_dotted, to_dict
from labelgen.errors import ConfigError
from trainer.data import DataConfig
from trainer.losses import LossConfig
from trainer.models import ModelConfig

PRESETS = ("paper", "small")
PRECISIONS = ("auto", "fp32", "bf16", "fp16")
SCHEDULES = ("constant", "cosine")


@dataclass(frozen=True)
class TrainConfig:
    """One training run. The paper (Sec. IV-A): Adam, batch 32, 640x192, 200 epochs, KITTI 00-08 without 03.

    labels: label folders or shard files; sequences: a selection such as '00-02,04-08' (empty: all);
    steps: stop after this many optimiser steps (0: ``epochs`` passes over the training windows);
    lr_min: the cosine schedule's floor; grad_clip: max global gradient norm (0: off);
    precision: fp32, bf16 (CPU or CUDA autocast), fp16 (CUDA, with a gradient scaler) or auto (bf16 on a
    CUDA device that supports it, else fp32); compile: torch.compile the model for the training steps;
    device: cpu, cuda or auto; init_encoder: FlowNetS-style weights for the CNN-Flow encoder (partial,
    by names and shapes); val_every / checkpoint_every / log_every: in steps (0: at the end of each epoch).
    """

    labels: tuple[str, ...] = ("labels/kitti",)
    sequences: str = "00-02,04-08"
    out: str = "runs/train"
    preset: str = "paper"
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    data: DataConfig = field(default_factory=DataConfig)
    batch_size: int = 32
    epochs: int = 200
    steps: int = 0
    lr: float = 1e-4
    lr_min: float = 1e-6
    schedule: str = "cosine"
    weight_decay: float = 0.0
    grad_clip: float = 10.0
    precision: str = "auto"
    device: str = "auto"
    seed: int = 0
    threads: int = 0
    init_encoder: str = ""
    log_every: int = 10
    val_every: int = 0
    checkpoint_every: int = 0
    compile: bool = False

    def problems(self) -> list[str]:
        """What is wrong with this config, model, loss and data included (empty list: nothing)."""
        problems = self.model.problems() + self.loss.problems() + self.data.problems()
        if self.preset not in PRESETS:
            problems.append(f"preset: expected one of {', '.join(PRESETS)}, found {self.preset!r}")
        if self.precision not in PRECISIONS:
            problems.append(f"precision: expected one of {', '.join(PRECISIONS)}, found {self.precision!r}")
        if self.schedule not in SCHEDULES:
            problems.append(f"schedule: expected one of {', '.join(SCHEDULES)}, found {self.schedule!r}")
        if self.device not in ("auto", "cpu", "cuda") and not self.device.startswith("cuda:"):
            problems.append(f"device: expected auto, cpu, cuda or cuda:N, found {self.device!r}")
        if self.batch_size < 1 or self.epochs < 1 or self.steps < 0:
            problems.append(
                f"batch_size, epochs >= 1 and steps >= 0; found {self.batch_size}, {self.epochs}, {self.steps}"
            )
        if not self.lr > 0 or self.lr_min < 0 or self.grad_clip < 0:
            problems.append(f"lr > 0, lr_min >= 0, grad_clip >= 0; found {self.lr}, {self.lr_min}, {self.grad_clip}")
        if not self.weight_decay >= 0 or self.threads < 0:
            problems.append(
                f"weight_decay >= 0 and threads >= 0 (0: torch's default); found {self.weight_decay}, {self.threads}"
            )
        if not self.labels:
            problems.append("labels: give at least one label folder or shard")
        if self.init_encoder and not self.model.use_vision:
            problems.append(
                "init_encoder needs a CNN-Flow encoder; the IMU-only model (model.use_vision=false) has none"
            )
        return problems

    def validate(self) -> None:
        configtree.validate(self)

    def to_dict(self) -> dict:
        return to_dict(self)


def load_train_config(path: Path | str | None = None, overrides: dict | None = None) -> TrainConfig:
    """Defaults (or the file's preset), then the file (a path, or a shipped config's name: config_file),
    then dotted overrides; validated once."""
    return configtree.load(None if path is None else config_file(path), overrides, from_dict)


def shipped_configs() -> dict[str, Path]:
    """The configs installed with the package (trainer/configs/NAME.yaml), by NAME: demo, synth-long."""
    folder = resources.files("trainer") / "configs"
    return {Path(f.name).stem: Path(str(f)) for f in folder.iterdir() if f.name.endswith((".yaml", ".toml"))}


def config_file(text: Path | str) -> Path:
    """A --config value: a file, or the name of a shipped config (``--config demo``) when no file has that name."""
    path = Path(text)
    if path.exists() or path.suffix or len(path.parts) > 1:
        return path
    shipped = shipped_configs()
    if str(path) in shipped:
        return shipped[str(path)]
    names = ", ".join(sorted(shipped))
    raise ConfigError(f"no such config file, and no shipped config of that name (shipped: {names})", path)


def overridden(cfg: TrainConfig, overrides: dict) -> TrainConfig:
    """cfg with dotted overrides applied, validated."""
    data = cfg.to_dict()
    for dotted, value in overrides.items():
        set_dotted(data, dotted, value)
    return from_dict(data)


def from_dict(data: dict) -> TrainConfig:
    """A nested dict (a file's contents, or a checkpoint's ``train_config``) -> validated TrainConfig."""
    data = dict(data)
    preset = data.get("preset", "paper")
    if preset == "small":
        base = to_dict(ModelConfig.small())
        data["model"] = _merge(base, data.get("model", {}))
    cfg = build(TrainConfig, data)
    cfg.validate()
    return cfg


def _merge(base: dict, top) -> dict:
    if not isinstance(top, dict):  # build() names the key that needs a table
        return top
    out = dict(base)
    for key, value in top.items():
        out[key] = _merge(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def replace(cfg: TrainConfig, **changes) -> TrainConfig:
    """dataclasses.replace, validated."""
    out = dataclasses.replace(cfg, **changes)
    out.validate()
    return out
