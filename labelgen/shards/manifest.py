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


def file_digest(path: Path) -> str:
    """sha256 of the file's bytes, hex."""
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()
