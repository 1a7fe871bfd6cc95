"""The labelgen configuration tree: dataclasses with defaults in code, files on top, one validation.

``load_config(path, overrides)`` reads YAML or TOML, applies dotted
overrides (``{"registration.backend": "kiss-icp"}``) and builds a
:class:`RunConfig`; unknown keys and badly typed values raise ConfigError
naming the key. ``config_hash`` identifies the label-affecting part.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path

import tomllib
import yaml

from labelgen.errors import ConfigError
from labelgen.pipeline import LabelConfig

FORMATS = ("mcap", "npz")
IMAGE_CODECS = ("raw", "png", "jpeg")


@dataclass(frozen=True)
class RunConfig:
    """A labelling run: the label pipeline plus how records are cut into shards and stored.

    imu_samples: IMU samples per pair after resampling each interval onto a
    uniform grid with both ends (11 = KITTI 10 Hz frames with 100 Hz IMU).
    image_codec: 'raw' (default: inside zstd MCAP chunks it is both smaller
    and 2.5x faster to read than PNG, bench/throughput.py), 'png' or 'jpeg'.
    """

    labels: LabelConfig = field(default_factory=LabelConfig)
    format: str = "mcap"
    shard_size: int = 100
    image_codec: str = "raw"
    colour: bool = False
    imu_samples: int = 11

    def validate(self) -> None:
        if self.format not in FORMATS:
            raise ConfigError(f"format: expected one of {', '.join(FORMATS)}, found '{self.format}'")
        if self.image_codec not in IMAGE_CODECS:
            raise ConfigError(f"image_codec: expected one of {', '.join(IMAGE_CODECS)}, found '{self.image_codec}'")
        if self.shard_size < 1:
            raise ConfigError(f"shard_size: expected >= 1 pairs, found {self.shard_size}")
        if self.imu_samples < 2:
            raise ConfigError(f"imu_samples: expected >= 2, found {self.imu_samples}")
        flow = self.labels.flow
        if flow.width < 16 or flow.height < 16:
            raise ConfigError(f"flow.width/height: expected at least 16x16, found {flow.width}x{flow.height}")


def to_dict(cfg) -> dict:
    """The config tree as plain JSON-serialisable data."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def config_hash(cfg: RunConfig) -> str:
    """sha256 (16 hex digits) of everything that changes a shard's content."""
    return hashlib.sha256(json.dumps(to_dict(cfg), sort_keys=True).encode()).hexdigest()[:16]


def _coerce(value, annotation, key: str):
    """Check and convert one value against a field annotation (str, int, float, bool, tuple, Optional)."""
    hints = typing.get_args(annotation)
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in hints:
            return None
        inner = [h for h in hints if h is not type(None)]
        return _coerce(value, inner[0], key)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{key}: expected a list, found {value!r}")
        item = hints[0] if hints else float
        return tuple(_coerce(v, item, key) for v in value)
    if annotation is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, found {value!r}")
        return value
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, found {value!r}")
        return value
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{key}: expected a number, found {value!r}")
        return float(value)
    if annotation is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, found {value!r}")
        return value
    raise ConfigError(f"{key}: cannot set a value of type {annotation}")


def build(cls, data: dict, prefix: str = ""):
    """Instantiate dataclass cls from nested dict data, defaults for what is missing."""
    if not isinstance(data, dict):
        raise ConfigError(f"{prefix or 'config'}: expected a table of settings, found {data!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        where = f"{prefix}." if prefix else ""
        raise ConfigError(
            f"unknown setting {', '.join(where + k for k in unknown)}; expected one of: "
            + ", ".join(sorted(where + k for k in fields))
        )
    values = {}
    for name, value in data.items():
        key = f"{prefix}.{name}" if prefix else name
        hint = hints[name]
        values[name] = build(hint, value, key) if dataclasses.is_dataclass(hint) else _coerce(value, hint, key)
    try:
        return cls(**values)
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{prefix or 'config'}: {exc}") from None


def _set_dotted(data: dict, dotted: str, value) -> None:
    node = data
    parts = dotted.split(".")
    for part in parts[:-1]:
        node = node.setdefault(part, {})
        if not isinstance(node, dict):
            raise ConfigError(f"{dotted}: '{part}' is a value, not a table")
    node[parts[-1]] = value


def read_config_file(path: Path) -> dict:
    """A YAML (.yaml/.yml) or TOML (.toml) file -> dict."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError("config file is missing", path)
    text = path.read_text()
    try:
        if path.suffix == ".toml":
            return tomllib.loads(text)
        if path.suffix in (".yaml", ".yml"):
            return yaml.safe_load(text) or {}
    except (tomllib.TOMLDecodeError, yaml.YAMLError) as exc:
        raise ConfigError(f"cannot parse config: {exc}", path) from None
    raise ConfigError(f"expected a .yaml, .yml or .toml file, found '{path.suffix}'", path)


def load_config(path: Path | None = None, overrides: dict | None = None) -> RunConfig:
    """Defaults, then the file, then dotted overrides; validated once."""
    data = read_config_file(path) if path is not None else {}
    for dotted, value in (overrides or {}).items():
        if value is not None:
            _set_dotted(data, dotted, value)
    try:
        cfg = build(RunConfig, data)
        cfg.validate()
    except ConfigError as exc:
        if path is None:
            raise
        raise ConfigError(str(exc), path) from None
    return cfg
