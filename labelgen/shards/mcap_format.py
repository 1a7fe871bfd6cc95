"""MCAP shards: chunked, zstd-compressed, CRC-protected, viewable in Foxglove as is.

Topics, one message per pair on each, all at log_time = publish_time = t_cur_ns:

- ``/labels``: ``deepvio.PairLabel`` (labelgen.shards.proto), the whole record.
- ``/camera/image``: ``foxglove.RawImage`` of image_cur, mono8 or rgb8, frame ``camera``.
- ``/camera/flow_preview``: ``foxglove.RawImage`` rgb8, the flow in the Middlebury colour wheel.
- ``/tf``: ``foxglove.FrameTransforms``, ``shard_origin`` -> ``camera``: the label poses
  T_prev_cur chained within the shard (rejected pairs included), the identity at the
  first record's previous frame; ``shard_origin`` -> ``camera_gt`` likewise from the
  ground truth, for as long as every pair so far has one. A preview only: the chain
  restarts at every shard.

The shard metadata is one metadata record ``deepvio``: each ShardInfo field as JSON.
Bytes are deterministic: fixed chunk size, no wall-clock times anywhere.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import IO

import numpy as np
import zstandard
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Chunk, Footer
from mcap.stream_reader import CRCValidationError, StreamReader, get_chunk_data_stream
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer
from mcap_protobuf.schema import register_schema

from labelgen import __version__
from labelgen.errors import ShardFormatError
from labelgen.shards import proto
from labelgen.shards.preview import chain_poses, flow_to_rgb
from labelgen.shards.record import PairLabel, ShardInfo

CHUNK_SIZE = 4 << 20  # bytes of messages per chunk before compression (a few pairs)
METADATA_NAME = "deepvio"
LABELS, IMAGE, FLOW_PREVIEW, TF = "/labels", "/camera/image", "/camera/flow_preview", "/tf"
ORIGIN_FRAME, CAMERA_FRAME, GT_FRAME = "shard_origin", "camera", "camera_gt"
# What the mcap, zstandard and protobuf libraries raise on a truncated or corrupt file.
LIBRARY_ERRORS = (McapError, ValueError, KeyError, IndexError, EOFError, struct.error, zstandard.ZstdError)


def write(stream: IO[bytes], records: Sequence[PairLabel], info: ShardInfo, image_codec: str) -> None:
    """Write checked records as one MCAP file to an open binary stream (not closed here)."""
    writer = Writer(stream, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD, enable_data_crcs=True)
    writer.start(profile="", library=f"labelgen/{__version__} {LIBRARY_IDENTIFIER}")
    writer.add_metadata(METADATA_NAME, info.to_strings())
    channels = _register_channels(writer)
    poses = chain_poses([r.T_prev_cur for r in records])
    gt_poses = chain_poses([r.gt_T_prev_cur for r in records])
    for seq, (r, T, T_gt) in enumerate(zip(records, poses, gt_poses, strict=True)):
        messages = {
            LABELS: proto.encode(r, image_codec),
            IMAGE: _raw_image(r.image_cur, r.t_cur_ns),
            FLOW_PREVIEW: _raw_image(flow_to_rgb(r.flow, r.valid), r.t_cur_ns),
            TF: _transforms(r.t_cur_ns, T, T_gt),
        }
        for topic, data in messages.items():
            writer.add_message(channels[topic], log_time=r.t_cur_ns, data=data, publish_time=r.t_cur_ns, sequence=seq)
    writer.finish()


def _register_channels(writer: Writer) -> dict[str, int]:
    labels = writer.register_schema(name=proto.MESSAGE_NAME, encoding="protobuf", data=proto.schema_bytes())
    image, tf = register_schema(writer, RawImage), register_schema(writer, FrameTransforms)
    schemas = {LABELS: labels, IMAGE: image, FLOW_PREVIEW: image, TF: tf}
    return {t: writer.register_channel(topic=t, message_encoding="protobuf", schema_id=s) for t, s in schemas.items()}


def _stamp(t_ns: int) -> Timestamp:
    return Timestamp(seconds=int(t_ns) // 1_000_000_000, nanos=int(t_ns) % 1_000_000_000)


def _raw_image(image: np.ndarray, t_ns: int) -> bytes:
    """(h, w) -> mono8, (h, w, 3) -> rgb8 foxglove.RawImage bytes."""
    h, w = image.shape[:2]
    channels = 1 if image.ndim == 2 else 3
    msg = RawImage(
        timestamp=_stamp(t_ns),
        frame_id=CAMERA_FRAME,
        width=w,
        height=h,
        encoding="mono8" if channels == 1 else "rgb8",
        step=w * channels,
        data=np.ascontiguousarray(image).tobytes(),
    )
    return msg.SerializeToString(deterministic=True)


def _transforms(t_ns: int, T: np.ndarray, T_gt: np.ndarray | None) -> bytes:
    from scipy.spatial.transform import Rotation

    msg = FrameTransforms()
    for child, pose in ((CAMERA_FRAME, T), (GT_FRAME, T_gt)):
        if pose is None:
            continue
        tf = msg.transforms.add(parent_frame_id=ORIGIN_FRAME, child_frame_id=child)
        tf.timestamp.CopyFrom(_stamp(t_ns))
        tf.translation.x, tf.translation.y, tf.translation.z = (float(x) for x in pose[:3, 3])
        x, y, z, w = Rotation.from_matrix(pose[:3, :3]).as_quat()
        tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w = float(x), float(y), float(z), float(w)
    return msg.SerializeToString(deterministic=True)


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
    return open(path, "rb")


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
