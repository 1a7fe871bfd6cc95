"""The config-tree machinery of both programs: dataclasses with defaults in code, files on top.

``load(path, overrides, make)`` reads YAML or TOML, applies dotted overrides
(``{"registration.backend": "kiss-icp"}``) and hands the nested dict to
``make`` (which builds the tree with :func:`build` and validates it once);
unknown keys and badly typed values raise ConfigError naming the key, and the
file when there is one.
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from collections.abc import Callable
from pathlib import Path

import yaml

from labelgen.errors import ConfigError

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib


def to_dict(cfg) -> dict:
    """The config tree as plain JSON-serialisable data."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def coerce(value, annotation, key: str):
    """Check and convert one value against a field annotation (str, int, float, bool, tuple, Optional)."""
    hints = typing.get_args(annotation)
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in hints:
            return None
        inner = [h for h in hints if h is not type(None)]
        return coerce(value, inner[0], key)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{key}: expected a list, found {value!r}")
        item = hints[0] if hints else float
        return tuple(coerce(v, item, key) for v in value)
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
        if not math.isfinite(value):
            raise ConfigError(f"{key}: expected a finite number, found {value!r}")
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
    odd = [k for k in data if not isinstance(k, str)]
    if odd:
        raise ConfigError(f"{prefix or 'config'}: setting names must be text, found {odd[0]!r}")
    unknown = sorted(set(data) - set(fields))
    if unknown:
        where = f"{prefix}." if prefix else ""
        names = (where + (k if k.isprintable() else repr(k)) for k in unknown)  # a newline stays on one line
        raise ConfigError(
            f"unknown setting {', '.join(names)}; expected one of: " + ", ".join(sorted(where + k for k in fields))
        )
    values = {}
    for name, value in data.items():
        key = f"{prefix}.{name}" if prefix else name
        hint = hints[name]
        values[name] = build(hint, value, key) if dataclasses.is_dataclass(hint) else coerce(value, hint, key)
    try:
        return cls(**values)
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{prefix or 'config'}: {exc}") from None


def set_dotted(data: dict, dotted: str, value) -> None:
    node = data
    parts = dotted.split(".")
    for part in parts[:-1]:
        node = node.setdefault(part, {})
        if not isinstance(node, dict):
            raise ConfigError(f"{dotted}: '{part}' is a value, not a table")
    node[parts[-1]] = value


def read_config_file(path: Path) -> dict:
    """A YAML (.yaml/.yml) or TOML (.toml) file -> dict; ConfigError naming the file when its top level
    is no table of settings (a YAML list or a bare value)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError("config file is missing", path)
    if path.suffix not in (".toml", ".yaml", ".yml"):
        raise ConfigError(f"expected a .yaml, .yml or .toml file, found '{path.suffix}'", path)
    try:
        text = path.read_text(encoding="utf-8")
        data = tomllib.loads(text) if path.suffix == ".toml" else yaml.safe_load(text)
    except UnicodeDecodeError as exc:
        raise ConfigError(f"not a text file: byte {exc.start} is not UTF-8 ({exc.reason})", path) from None
    except (tomllib.TOMLDecodeError, yaml.YAMLError, ValueError) as exc:  # ValueError: e.g. a bad YAML date
        raise ConfigError(f"cannot parse config: {' '.join(str(exc).split())}", path) from None
    except RecursionError:
        raise ConfigError("cannot parse config: nested too deeply", path) from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        found = f"a {type(data).__name__}" if isinstance(data, list) else repr(data)
        raise ConfigError(f"expected a table of settings (key: value lines) at the top, found {found}", path)
    return data


def validate(cfg, error: type[Exception] = ConfigError) -> None:
    """Raise one error listing every problem of a config tree (its root's ``problems()``).

    error: ConfigError, or ValueError for a dataclass that validates itself on construction and
    whose callers word the message (:func:`build` names the key; parse_perturbations the item).
    """
    found = cfg.problems()
    if found:
        raise error("; ".join(found))


def load(path: Path | None, overrides: dict | None, make: Callable[[dict], typing.Any]):
    """Defaults, then the file, then dotted overrides (None values skipped), through make(data); a
    ConfigError from make names the file."""
    data = read_config_file(path) if path is not None else {}
    for dotted, value in (overrides or {}).items():
        if value is not None:
            set_dotted(data, dotted, value)
    try:
        return make(data)
    except ConfigError as exc:
        if path is None:
            raise
        raise ConfigError(str(exc), path) from None
