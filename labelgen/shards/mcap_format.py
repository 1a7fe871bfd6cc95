"""MCAP shards: chunked, zstd-compressed, CRC-protected, viewable in Foxglove as is.

Topics, one message per pair on each, all at log_time = publish_time = t_cur_ns:

- ``/labels``: ``deepvio.PairLabel`` (labelgen.shards.proto; the commented
  ``labelgen/shards/pair_label.proto`` gives every byte layout), the whole record.
- ``/camera/image``: ``foxglove.RawImage`` of image_cur, mono8 or rgb8, frame ``camera_optical``.
- ``/camera/flow_preview``: ``foxglove.RawImage`` rgb8, the flow in the Middlebury colour wheel.
- ``/camera/calibration``: ``foxglove.CameraCalibration`` of the images: K at the training
  resolution, no distortion (the images are rectified), P = [K | 0], frame ``camera_optical``.
- ``/tf``: ``foxglove.FrameTransforms``. The root ``world`` is z-up: x forward, y left, z up
  of the sequence's first camera (frame 0). ``world`` -> ``camera`` (same axes, moving with
  the camera) is the label poses T_prev_cur, rejected pairs' included, chained from the
  shard's start_pose (:class:`ShardInfo`: the ground-truth pose of its first frame, or
  without ground truth the same label chain over every earlier pair of the sequence, which
  labelgen.run carries from shard to shard), so every shard of a sequence lies in the same
  world frame; ``camera`` -> ``camera_optical`` (x right, y down, z forward) is the fixed
  axis change the images and calibration use; ``world`` -> ``camera_gt`` is the ground
  truth chained likewise, for as long as every pair so far has one. A shard without a
  start_pose (schema 1, or written before its predecessor was finished) starts at the origin.
- ``/trajectory/labels`` and ``/trajectory/gt``: ``foxglove.PosesInFrame`` in ``world``, one
  message each at the first pair's time: the shard's trail, its start pose and then the pose of
  every pair's current frame, the same poses as world -> camera and world -> camera_gt on /tf
  (the ground-truth trail as far as the ground truth goes; no message without any), so the 3D
  panel draws both trails whole from the shard's first frame on.

The shard metadata is one metadata record ``deepvio``: the ShardInfo fields as plain strings
(text as is, integers in decimal, config / calibration / start_pose as JSON), and
``labels_message`` / ``labels_proto`` naming the /labels schema and its .proto file.

Layout: the header and the metadata, then one zstd chunk per CHUNK_PAIRS pairs counted from the
shard's first (the first chunk opening with the schemas and channels), each followed by its message
indexes, then one chunk of both trails and every /tf message, and the summary (schemas, channels, statistics, chunk
and metadata indexes, summary offsets). A pair's chunk does not depend on the start pose nor on any
other pair, so the worker that labels a range of a shard compresses its chunks (:func:`encode_chunks`)
and the process writing the shard only places them (labelgen.shards.mcap_file); the /tf chunk overlaps
the others in log time, as MCAP allows, and readers of the index (Foxglove, ``mcap.reader``) merge them. Bytes are
deterministic: fixed chunks, no wall-clock times anywhere. Only the metadata, the trails and /tf depend on
the start pose: :func:`restart` gives a written shard another one by copying every other message.
"""

from __future__ import annotations

import os
import struct
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import replace
from pathlib import Path
from typing import IO

import numpy as np
import zstandard
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Footer, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader, get_chunk_data_stream
from mcap.writer import LIBRARY_IDENTIFIER
from mcap_protobuf.schema import build_file_descriptor_set

from labelgen import __version__
from labelgen.core.geometry import chain
from labelgen.errors import ShardFormatError
from labelgen.shards import proto
from labelgen.shards.foxglove import (
    BODY_T_OPTICAL,
    calibration_message,
    quaternions,
    raw_image_message,
    trail_message,
    transforms_message,
)
from labelgen.shards.mcap_file import EncodedChunk, encode_chunk, write_file
from labelgen.shards.preview import flow_to_rgb
from labelgen.shards.record import PairLabel, ShardInfo

CHUNK_PAIRS = 2  # pairs per chunk, counted from the shard's first pair (labelgen.pieces cuts on them)
METADATA_NAME = "deepvio"
LABELS, IMAGE, FLOW_PREVIEW, TF = "/labels", "/camera/image", "/camera/flow_preview", "/tf"
CALIBRATION = "/camera/calibration"
LABELS_TRAIL, GT_TRAIL = "/trajectory/labels", "/trajectory/gt"
START_DEPENDENT = (TF, LABELS_TRAIL, GT_TRAIL)  # the topics made from the start pose, not copied by restart
# What the mcap, zstandard and protobuf libraries raise on a truncated or corrupt file; OSError and
# OverflowError where a corrupt footer or index sends a seek to an offset the system refuses.
LIBRARY_ERRORS = (
    McapError, ValueError, KeyError, IndexError, EOFError, struct.error, zstandard.ZstdError, OSError, OverflowError,
)  # fmt: skip


def _schema(schema_id: int, message_class) -> Schema:
    data = build_file_descriptor_set(message_class).SerializeToString()
    return Schema(id=schema_id, name=message_class.DESCRIPTOR.full_name, encoding="protobuf", data=data)


# Schemas and channels, with fixed ids: the shard's first chunk opens with them, the summary repeats them.
SCHEMAS = (
    Schema(id=1, name=proto.MESSAGE_NAME, encoding="protobuf", data=proto.schema_bytes()),
    _schema(2, RawImage),
    _schema(3, FrameTransforms),
    _schema(4, CameraCalibration),
    _schema(5, PosesInFrame),
)
_TOPIC_SCHEMAS = {LABELS: 1, IMAGE: 2, FLOW_PREVIEW: 2, CALIBRATION: 4, TF: 3, LABELS_TRAIL: 5, GT_TRAIL: 5}
CHANNELS = tuple(
    Channel(id=i, topic=topic, message_encoding="protobuf", schema_id=schema, metadata={})
    for i, (topic, schema) in enumerate(_TOPIC_SCHEMAS.items(), start=1)
)
CHANNEL_IDS = {c.topic: c.id for c in CHANNELS}


def write(
    stream: IO[bytes],
    records: Sequence[PairLabel],
    info: ShardInfo,
    image_codec: str,
    chunks: Sequence[EncodedChunk] | None = None,
) -> None:
    """Write checked records as one MCAP file to an open binary stream (not closed here).

    chunks: the records' encode_chunks when they were made already (by the workers that labelled
    them, so that the process writing the shard only places them)."""
    if chunks is None:
        chunks = encode_chunks(records, info, image_codec, info.first)
    steps = [(r.T_prev_cur, r.gt_T_prev_cur) for r in records]
    _assemble(stream, info, [r.t_cur_ns for r in records], list(chunks), steps)


def record_messages(r: PairLabel, info: ShardInfo, image_codec: str) -> dict[str, bytes]:
    """A checked record's messages on every topic but /tf (which depends on the shard's start pose):
    topic -> serialized bytes. info: the metadata of its shard (or of a piece of it: the calibration)."""
    return {
        LABELS: proto.encode(r, image_codec),
        IMAGE: raw_image_message(r.image_cur, r.t_cur_ns),
        FLOW_PREVIEW: raw_image_message(flow_to_rgb(r.flow, r.valid), r.t_cur_ns),
        CALIBRATION: calibration_message(info.calibration, r.t_cur_ns),
    }


def encode_chunks(
    records: Sequence[PairLabel], info: ShardInfo, image_codec: str, shard_first: int
) -> list[EncodedChunk]:
    """The chunks of consecutive checked records of the shard whose first pair is shard_first; the first
    record must open a chunk (ValueError otherwise). info: as for record_messages."""
    offset = records[0].index_cur - shard_first if records else 0
    return _chunks([record_messages(r, info, image_codec) for r in records], [r.t_cur_ns for r in records], offset)


def _chunks(messages: list[dict[str, bytes]], times: list[int], offset: int) -> list[EncodedChunk]:
    """The chunks of consecutive pairs' messages (topic -> bytes, all but /tf) at times (ns), the first
    pair the offset-th of its shard (0-based; each message's sequence is its pair's number): CHUNK_PAIRS
    pairs a chunk counted from the shard's first, that one opening with the schemas and channels."""
    if offset % CHUNK_PAIRS:
        raise ValueError(f"a shard's chunks hold {CHUNK_PAIRS} pairs each: its pair {offset} opens none")
    chunks = []
    for k in range(0, len(messages), CHUNK_PAIRS):
        group = range(k, min(k + CHUNK_PAIRS, len(messages)))
        found = [(CHANNEL_IDS[topic], times[i], data, offset + i) for i in group for topic, data in messages[i].items()]
        chunks.append(encode_chunk(found, opening=(*SCHEMAS, *CHANNELS) if offset + k == 0 else ()))
    return chunks


def restart(source: IO[bytes], stream: IO[bytes], start_pose: list, start_pose_source: str) -> list[np.ndarray]:
    """Write the MCAP shard read from source again with another start_pose: the metadata, the trails and
    /tf change,
    every other message is copied as it is (nothing is decoded but the poses), so the bytes are those
    :func:`write` gives the shard's records with that start pose. Returns the records' T_prev_cur."""
    info, channels, times, messages, steps = None, {}, [], [], []
    try:
        for record in StreamReader(source, validate_crcs=True).records:
            if isinstance(record, Metadata) and record.name == METADATA_NAME:
                info = ShardInfo.from_strings(record.metadata, Path(getattr(source, "name", "<shard bytes>")))
            elif isinstance(record, Channel):
                channels[record.id] = record.topic
            elif isinstance(record, Message) and channels[record.channel_id] not in START_DEPENDENT:
                if channels[record.channel_id] == LABELS:
                    times.append(record.log_time)
                    messages.append({})
                    steps.append(proto.decode_poses(record.data))
                messages[-1][channels[record.channel_id]] = record.data
    except LIBRARY_ERRORS as exc:
        raise ValueError(f"cannot read the shard to restart it ({type(exc).__name__}: {exc})") from exc
    if info is None:
        raise ValueError(f"no {METADATA_NAME!r} metadata record: not a labelgen shard")
    info = replace(info, start_pose=start_pose, start_pose_source=start_pose_source)
    if info.problems():
        raise ValueError(f"cannot restart the shard: {'; '.join(info.problems())}")
    _assemble(stream, info, times, _chunks(messages, times, 0), steps)
    return [T for T, _ in steps]


def _assemble(stream: IO[bytes], info: ShardInfo, times: list[int], chunks: list[EncodedChunk], steps: list) -> None:
    """The file of a shard: its metadata, the pairs' chunks as they are, then a chunk of their trails and /tf
    chained from info.start_pose over steps ((T_prev_cur, gt_T_prev_cur or None) per record, at times)."""
    metadata = info.to_strings() | {"labels_message": proto.MESSAGE_NAME, "labels_proto": proto.PROTO_RESOURCE}
    labels, truth = (_body_poses(info.start_pose, [step[k] for step in steps]) for k in (0, 1))
    rotations = [quaternions(labels), quaternions(truth)]
    tf = [
        (CHANNEL_IDS[TF], t, transforms_message(t, T, T_gt, q, q_gt), i)
        for i, (t, T, T_gt, q, q_gt) in enumerate(zip(times, labels, truth, *rotations, strict=True))
    ]
    start = _body(np.eye(4) if info.start_pose is None else np.asarray(info.start_pose, dtype=np.float64))
    trails = [
        (CHANNEL_IDS[topic], times[0], trail_message(times[0], [start, *poses], [quaternions([start])[0], *q]), 0)
        for topic, poses, q in ((LABELS_TRAIL, labels, rotations[0]), (GT_TRAIL, truth, rotations[1]))
        if times and poses[0] is not None
    ]
    library = f"labelgen/{__version__} {LIBRARY_IDENTIFIER}"
    last = encode_chunk(trails + tf)
    write_file(stream, library, Metadata(METADATA_NAME, metadata), [*chunks, last], SCHEMAS, CHANNELS)


def chained_poses(start_pose, steps: Sequence[np.ndarray | None]) -> list[np.ndarray | None]:
    """T_0_k (4, 4), optical axes, of the frame after each step: steps (T_prev_cur, or ground truth) chained
    left to right from start_pose (4x4 nested list, the pose of the frame before the first step in the
    optical frame of the sequence's frame 0; None: the identity). A None step ends the chain (None after it).

    The last pose is the start_pose of the shard that follows (labelgen.run): chained this one way, a
    sequence cut into shards lies in the world frame exactly as it would in one shard.
    """
    start = None if start_pose is None else np.asarray(start_pose, dtype=np.float64)
    known = next((k for k, step in enumerate(steps) if step is None), len(steps))  # the steps before a None
    poses = chain(np.asarray(steps[:known]).reshape(-1, 4, 4), first=start)[1:]  # without the start itself
    return [*poses, *[None] * (len(steps) - known)]


def world_poses(records: Sequence[PairLabel], start_pose, ground_truth: bool) -> list[np.ndarray | None]:
    """T_world_camera (4, 4) of each record's current frame, camera in body axes (x forward, z up).

    The label (or ground-truth) steps chained from start_pose (:func:`chained_poses`), then both ends
    turned from optical to body axes. A missing ground-truth step ends the ground-truth chain (None after it).
    """
    return _body_poses(start_pose, [r.gt_T_prev_cur if ground_truth else r.T_prev_cur for r in records])


def _body_poses(start_pose, steps: Sequence[np.ndarray | None]) -> list[np.ndarray | None]:
    """chained_poses with both ends turned from optical to body axes (None stays None)."""
    return [None if T is None else _body(T) for T in chained_poses(start_pose, steps)]


def _body(T: np.ndarray) -> np.ndarray:
    """A pose between optical frames -> the same pose between body frames."""
    return BODY_T_OPTICAL @ T @ BODY_T_OPTICAL.T


def read_info(path: Path) -> ShardInfo:
    with _open(path) as f:
        try:
            return _info(make_reader(f, validate_crcs=True), path)
        except LIBRARY_ERRORS as exc:
            raise _corrupt(path, exc) from exc


def iter_records(path: Path) -> Iterator[PairLabel]:
    """Decode the /labels messages in file order; checks the count against the metadata at the end."""
    with _open(path) as f:
        try:
            reader = make_reader(f, validate_crcs=True)
            info = _info(reader, path)
            count = 0
            for schema, _, message in reader.iter_messages(topics=[LABELS]):
                if schema is None or schema.name != proto.MESSAGE_NAME:
                    found = None if schema is None else schema.name
                    raise ShardFormatError(f"{LABELS} must carry {proto.MESSAGE_NAME}, found {found}", path)
                yield _decode(message.data, count, path)
                count += 1
        except LIBRARY_ERRORS as exc:
            raise _corrupt(path, exc) from exc
    if count != info.records:
        raise ShardFormatError(f"metadata promises {info.records} records, found {count}", path)


def _decode(data: bytes, index: int, path: Path) -> PairLabel:
    try:
        return proto.decode(data)
    except ValueError as exc:
        raise ShardFormatError(f"record {index}: {exc}", path) from exc


def _info(reader, path: Path) -> ShardInfo:
    for metadata in reader.iter_metadata():
        if metadata.name == METADATA_NAME:
            return ShardInfo.from_strings(metadata.metadata, path)
    raise ShardFormatError(f"no {METADATA_NAME!r} metadata record: not a labelgen shard", path)


def _open(path: Path) -> IO[bytes]:
    if not path.is_file():
        raise ShardFormatError("shard file is missing", path)
    return _Bounded(open(path, "rb"))


class _Bounded:
    """A binary file whose read(n) never asks for more than the bytes left: a corrupt record length
    (read from the file) then ends in a short read the MCAP reader reports, not in a buffer of that size."""

    def __init__(self, f: IO[bytes]) -> None:
        self._f = f
        self._size = os.fstat(f.fileno()).st_size

    def read(self, n: int = -1) -> bytes:
        left = max(self._size - self._f.tell(), 0)
        return self._f.read(left if n is None or n < 0 or n > left else n)

    def __getattr__(self, name: str):
        return getattr(self._f, name)

    def __enter__(self) -> _Bounded:
        return self

    def __exit__(self, *exc) -> None:
        self._f.close()


def _corrupt(path: Path, exc: Exception) -> ShardFormatError:
    return ShardFormatError(f"truncated or corrupt MCAP ({type(exc).__name__}: {exc})", path)


def integrity_problems(path: Path) -> list[str]:
    """Read the whole file record by record: data-section, chunk and summary CRCs, framing, magic."""
    problems, chunks = [], 0
    with _open(path) as f:
        try:
            for record in StreamReader(f, validate_crcs=True, emit_chunks=True).records:
                if isinstance(record, Chunk):
                    problems += _chunk_problems(record, chunks, path)
                    chunks += 1
                elif isinstance(record, Footer):
                    problems += _summary_problems(f, record, path)
        except CRCValidationError as exc:
            problems.append(f"{path}: CRC mismatch in the data section: {exc}")
        except LIBRARY_ERRORS as exc:
            problems.append(f"{path}: truncated or corrupt after {chunks} chunks ({type(exc).__name__}: {exc})")
    return problems


def _chunk_problems(chunk: Chunk, index: int, path: Path) -> list[str]:
    try:
        get_chunk_data_stream(chunk, validate_crc=True)
    except CRCValidationError as exc:
        return [f"{path}: chunk {index}: CRC mismatch: {exc}"]
    except LIBRARY_ERRORS as exc:
        return [f"{path}: chunk {index}: cannot decompress ({type(exc).__name__}: {exc})"]
    return []


def _summary_problems(f: IO[bytes], footer: Footer, path: Path) -> list[str]:
    """The footer's CRC covers the summary section and the footer up to the CRC itself."""
    if footer.summary_crc == 0 or footer.summary_start == 0:
        return []
    footer_end = f.tell()  # the reader stands right after the footer record
    f.seek(footer.summary_start)
    crc = zlib.crc32(f.read(footer_end - 4 - footer.summary_start))
    f.seek(footer_end)
    if crc != footer.summary_crc:
        return [f"{path}: CRC mismatch in the summary section: expected {footer.summary_crc}, calculated {crc}"]
    return []
