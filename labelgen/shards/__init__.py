"""Label shards: the contract between labelgen and the trainer.

A shard holds the :class:`PairLabel` records of one contiguous range of
frame pairs of one sequence, plus a :class:`ShardInfo` (schema version, code
version, full config, calibration, ids, range). Two formats with the same
content, chosen by suffix: ``.mcap`` (default; chunked zstd with CRCs,
opens in Foxglove with image, flow-preview, calibration and pose topics, see
:mod:`labelgen.shards.mcap_format`) and ``.npz`` (stacked numpy arrays, see
:mod:`labelgen.shards.npz_format`).

This package is imported by the trainer: it must never import torch or open3d.
"""

from labelgen.shards.api import (
    SUFFIXES,
    encode_shard,
    find_shards,
    iter_records,
    pre_encode,
    read_info,
    restart_shard,
    shard_files,
    verify_shard,
    write_shard,
)
from labelgen.shards.preview import flow_to_rgb
from labelgen.shards.record import SCHEMA_VERSION, PairLabel, ShardInfo

__all__ = [
    "SCHEMA_VERSION",
    "SUFFIXES",
    "PairLabel",
    "ShardInfo",
    "encode_shard",
    "find_shards",
    "flow_to_rgb",
    "iter_records",
    "pre_encode",
    "read_info",
    "restart_shard",
    "shard_files",
    "verify_shard",
    "write_shard",
]
