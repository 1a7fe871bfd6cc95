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
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ShardFormatError(f"not valid JSON ({exc}); remove it to remake every shard", path) from None
    shards = manifest.get("shards") if isinstance(manifest, dict) else None
    if not isinstance(shards, dict) or not all(isinstance(e, dict) for e in shards.values()):
        found = type(shards if isinstance(manifest, dict) else manifest).__name__
        raise ShardFormatError(
            f'expected {{"shards": {{name: {{...}}}}}}, found {found}; remove it to remake every shard', path
        )
    return manifest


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
