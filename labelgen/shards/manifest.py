"""The manifest of a label folder: ``manifest.json`` lists the finished shards of a labelling run.

``{"shards": {name: entry}}``, one entry per finished shard with its config
hash, code version, record count, size in bytes, sha256 content digest and
per-shard statistics (labelgen.run writes it). Readers of a folder trust only
the shards it lists, and a rerun skips a shard only when its size and digest
still match.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

from labelgen.errors import ShardFormatError

MANIFEST = "manifest.json"


def read_manifest(folder: Path) -> dict | None:
    """The folder's manifest ({"shards": {name: entry}}), None without one; ShardFormatError when malformed."""
    path = Path(folder) / MANIFEST
    if not path.is_file():
        return None
    try:
        manifest = json.loads(path.read_text())
    except ValueError as exc:  # JSONDecodeError, UnicodeDecodeError, an integer of too many digits
        raise ShardFormatError(f"not valid JSON ({exc}); remove it to remake every shard", path) from None
    except RecursionError:
        raise ShardFormatError("not valid JSON (nested too deeply); remove it to remake every shard", path) from None
    shards = manifest.get("shards") if isinstance(manifest, dict) else None
    if not isinstance(shards, dict) or not all(isinstance(e, dict) for e in shards.values()):
        found = type(shards if isinstance(manifest, dict) else manifest).__name__
        raise ShardFormatError(
            f'expected {{"shards": {{name: {{...}}}}}}, found {found}; remove it to remake every shard', path
        )
    for name, entry in shards.items():
        problem = entry_problem(entry)
        if problem:
            raise ShardFormatError(f"entry {name!r}: {problem}; remove it to remake every shard", path)
    return manifest


# The fields of an entry that readers use, with their JSON types; labelgen.run.records.ShardStats' fields.
_INT_KEYS, _TEXT_KEYS = ("bytes", "records", "first", "last"), ("sha256", "config_hash", "code_version", "sequence")
STATS_FIELDS = ("pairs", "rejected", "fitness_sum", "coverage_sum", "se3", "gt_se3", "epe_sum", "epe_pairs", "truth")


def entry_problem(entry: dict) -> str | None:
    """What is wrong with the types of a manifest entry's fields (None: nothing); fields it lacks are left to
    its readers, which treat the shard as not finished."""
    for key in _INT_KEYS:
        if key in entry and not _count(entry[key]):
            return f"{key} must be a non-negative integer, found {entry[key]!r}"
    for key in _TEXT_KEYS:
        if key in entry and not isinstance(entry[key], str):
            return f"{key} must be a string, found {entry[key]!r}"
    stats = entry.get("stats")
    if stats is None and "stats" not in entry:
        return None
    if (
        not isinstance(stats, dict)
        or set(stats) - set(STATS_FIELDS)
        or not {"pairs", "rejected", "coverage_sum"} <= set(stats)
    ):
        return f"stats must be an object of {', '.join(STATS_FIELDS)} with pairs, rejected and coverage_sum"
    rejected = stats["rejected"]
    if not _count(stats["pairs"]) or not isinstance(rejected, dict) or not all(map(_count, rejected.values())):
        return (
            f"stats.pairs must be a count and stats.rejected counts by reason, found {stats['pairs']!r}, {rejected!r}"
        )
    if sum(rejected.values()) > stats["pairs"]:
        return f"stats reject {sum(rejected.values())} of {stats['pairs']} pairs"
    for key in ("fitness_sum", "coverage_sum", "epe_sum"):
        if key in stats and not (_number(stats[key]) and stats[key] >= 0):
            return f"stats.{key} must be a finite number >= 0, found {stats[key]!r}"
    if "epe_pairs" in stats and not _count(stats["epe_pairs"]):
        return f"stats.epe_pairs must be a count, found {stats['epe_pairs']!r}"
    for key in ("se3", "gt_se3"):
        steps = stats.get(key, [])
        if not isinstance(steps, list) or not all(
            (key == "gt_se3" and s is None) or (isinstance(s, list) and len(s) == 6 and all(map(_number, s)))
            for s in steps
        ):
            return f"stats.{key} must be a list of 6 finite numbers per pair"
    if "truth" in stats and not isinstance(stats["truth"], dict):
        return f"stats.truth must be an object, found {stats['truth']!r}"
    return None


def _count(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def _number(value) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


class ManifestText:
    """The text of a manifest, ``json.dumps(manifest, indent=1, sort_keys=True)`` character for character,
    with each shard entry encoded once and kept: a run saves the manifest after every shard, and encoding
    it whole each time grows with the square of the shards (232 saves of 100-pair entries, about KITTI
    00-10: 61.9 s of the driver's time with the whole manifest encoded each time, 8.9 s so, an 8.6 MB
    text at the end; bench/throughput.py).

    An entry is encoded again when the manifest holds another object under its name; one changed in place
    after a save must be put back as a new dict (labelgen.run makes a new one for every shard it writes).
    """

    def __init__(self) -> None:
        self._entries: dict[str, tuple[dict, str]] = {}  # name -> (the entry encoded, its text at depth 2)

    def __call__(self, manifest: dict) -> str:
        fields = [f" {json.dumps(key)}: {self._value(key, manifest[key])}" for key in sorted(manifest)]
        return "{\n" + ",\n".join(fields) + "\n}" if fields else "{}"

    def _value(self, key: str, value) -> str:
        if key != "shards" or not isinstance(value, dict) or not value:
            return _nested(value, 1)
        kept = {}
        for name, entry in value.items():
            done = self._entries.get(name)
            kept[name] = done if done is not None and done[0] is entry else (entry, _nested(entry, 2))
        self._entries = kept
        return "{\n" + ",\n".join(f"  {json.dumps(name)}: {kept[name][1]}" for name in sorted(kept)) + "\n }"


def _nested(value, depth: int) -> str:
    """value as json.dumps(..., indent=1, sort_keys=True) writes it depth levels down."""
    return json.dumps(value, indent=1, sort_keys=True).replace("\n", "\n" + " " * depth)


def config_digest(config: dict) -> str:
    """The config hash a manifest entry lists (``config_hash``) of a labelling config as plain data (a
    shard's ShardInfo.config): sha256, 16 hex digits, of its sorted JSON, with the torch device counted
    only for PSMNet (SGBM labels hash as they did when the device defaulted to cpu)."""
    data = json.loads(json.dumps(config))
    disparity = data.get("labels", {}).get("disparity", {})
    if isinstance(disparity, dict) and disparity.get("backend") != "psmnet" and "device" in disparity:
        disparity["device"] = "cpu"
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


def file_digest(path: Path) -> str:
    """sha256 of the file's bytes, hex."""
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()
