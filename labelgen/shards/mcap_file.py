"""MCAP files assembled from chunks compressed elsewhere (the labelling workers), on the record types
of the ``mcap`` package, whose Writer compresses every chunk itself.

A file is the magic, a header, metadata records, the chunks each followed by its message indexes, the
data section's end with its CRC, and the summary: schemas, channels, statistics, chunk and metadata
indexes, each group listed by a summary offset, then the footer with the summary's CRC and the magic.
Chunks may overlap in log time (MCAP allows it; readers of the index merge them).
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import IO

import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

MAGIC = b"\x89MCAP0\r\n"


@dataclass(frozen=True)
class EncodedChunk:
    """Messages as one compressed MCAP chunk, made where they were made so that the process writing the
    file only places it: record, the serialized Chunk record; index, its MessageIndex records,
    index_offsets the offset of each channel's within index; counts: messages per channel id; the
    log-time span and the sizes that the summary's ChunkIndex lists."""

    record: bytes
    index: bytes
    index_offsets: dict[int, int]
    counts: dict[int, int]
    start_ns: int
    end_ns: int
    compressed_size: int
    uncompressed_size: int


def encode_chunk(messages: list[tuple[int, int, bytes, int]], opening: Sequence = ()) -> EncodedChunk:
    """One zstd chunk of messages (channel id, log time ns, data, sequence) in this order, after the
    records of opening (the schemas and channels, in a file's first chunk)."""
    body, indexes = RecordBuilder(), {}
    for record in opening:
        record.write(body)
    for channel, t_ns, data, sequence in messages:
        indexes.setdefault(channel, MessageIndex(channel_id=channel, records=[])).records.append((t_ns, body.count))
        Message(channel_id=channel, log_time=t_ns, data=data, publish_time=t_ns, sequence=sequence).write(body)
    data = body.end()
    compressed = zstandard.compress(data)
    times = [t_ns for _, t_ns, _, _ in messages]
    start, end = (min(times), max(times)) if times else (0, 0)
    out = RecordBuilder()
    chunk = Chunk(
        compression="zstd", data=compressed, message_start_time=start, message_end_time=end,
        uncompressed_crc=zlib.crc32(data), uncompressed_size=len(data),
    )  # fmt: skip
    chunk.write(out)
    record = out.end()
    offsets = {}
    for channel, index in indexes.items():
        offsets[channel] = out.count
        index.write(out)
    counts = {channel: len(index.records) for channel, index in indexes.items()}
    return EncodedChunk(record, out.end(), offsets, counts, start, end, len(compressed), len(data))


def write_file(
    stream: IO[bytes],
    library: str,
    metadata: Metadata,
    chunks: Sequence[EncodedChunk],
    schemas: Sequence[Schema],
    channels: Sequence[Channel],
) -> None:
    """One MCAP file on stream: the metadata record, the chunks in this order (the first one opening with
    the schemas and channels), and the summary that indexes them; library: the header's writer name."""
    data = _DataSection(stream)
    data.record(Header(profile="", library=library))
    at = data.offset
    metadata_index = MetadataIndex(offset=at, length=data.record(metadata), name=metadata.name)
    chunk_indexes = [data.chunk(c) for c in chunks]
    counts = {c.id: sum(chunk.counts.get(c.id, 0) for chunk in chunks) for c in channels}
    timed = [c for c in chunks if sum(c.counts.values())]
    statistics = Statistics(
        message_count=sum(counts.values()), schema_count=len(schemas), channel_count=len(channels),
        attachment_count=0, metadata_count=1, chunk_count=len(chunks),
        message_start_time=min((c.start_ns for c in timed), default=0),
        message_end_time=max((c.end_ns for c in timed), default=0), channel_message_counts=counts,
    )  # fmt: skip
    summary_start = data.end()
    groups = [
        (Opcode.SCHEMA, schemas), (Opcode.CHANNEL, channels), (Opcode.STATISTICS, [statistics]),
        (Opcode.CHUNK_INDEX, chunk_indexes), (Opcode.METADATA_INDEX, [metadata_index]),
    ]  # fmt: skip
    _write_summary(stream, summary_start, groups)


class _DataSection:
    """Writes the records of a file's data section from the magic on, keeping the offset and the CRC."""

    def __init__(self, stream: IO[bytes]):
        self._stream, self.offset, self.crc = stream, 0, 0
        self._put(MAGIC)

    def _put(self, data: bytes) -> None:
        self._stream.write(data)
        self.offset += len(data)
        self.crc = zlib.crc32(data, self.crc)

    def record(self, record) -> int:
        """Write an mcap.records record; its length."""
        builder = RecordBuilder()
        record.write(builder)
        data = builder.end()
        self._put(data)
        return len(data)

    def chunk(self, chunk: EncodedChunk) -> ChunkIndex:
        """Place an encoded chunk and its message indexes; the summary's index of it."""
        start = self.offset
        self._put(chunk.record)
        indexes = self.offset
        self._put(chunk.index)
        return ChunkIndex(
            message_start_time=chunk.start_ns, message_end_time=chunk.end_ns, chunk_start_offset=start,
            chunk_length=len(chunk.record), message_index_length=len(chunk.index), compression="zstd",
            message_index_offsets={channel: indexes + o for channel, o in chunk.index_offsets.items()},
            compressed_size=chunk.compressed_size, uncompressed_size=chunk.uncompressed_size,
        )  # fmt: skip

    def end(self) -> int:
        """Close the data section with its CRC; the offset of the summary that follows."""
        builder = RecordBuilder()
        DataEnd(data_section_crc=self.crc).write(builder)
        self._put(builder.end())
        return self.offset


def _write_summary(stream: IO[bytes], start: int, groups: list[tuple[int, Sequence]]) -> None:
    """The summary section at file offset start (its groups of records, each listed by a summary offset),
    the footer with the summary's CRC, and the closing magic."""
    builder, offsets = RecordBuilder(), []
    for opcode, records in groups:
        group_start = builder.count
        for record in records:
            record.write(builder)
        offsets.append(SummaryOffset(opcode, start + group_start, builder.count - group_start))
    offset_start = start + builder.count
    for offset in offsets:
        offset.write(builder)
    summary = builder.end()
    footer_fields = struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, start, offset_start)
    crc = zlib.crc32(footer_fields, zlib.crc32(summary))
    builder = RecordBuilder()
    Footer(summary_start=start, summary_offset_start=offset_start, summary_crc=crc).write(builder)
    stream.write(summary + builder.end() + MAGIC)
