"""Repair in place an MCAP file left unfinished (a crash, a full disk): keep every complete chunk.

The recorder's :class:`~athena_ros.episodes.mcap_bag.BagFile` writes small chunks and ends
them often, so an unfinished file is a valid data section cut short. :func:`repair` walks the
records from the start, stops at the first one that is cut short, fails its CRC, or belongs
to a summary (an earlier repair or close that did not finish), truncates the file there and
appends a fresh summary (schemas, channels, statistics, chunk indexes) and footer. It only
ever shortens the file to a point it has verified and then appends a few kilobytes, so it
needs almost no free space and can be run again after any failure with the same result.
"""

from __future__ import annotations

import os
import struct
import zlib
from collections import defaultdict
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path

from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    MessageIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.stream_reader import get_chunk_data_stream
from mcap.writer import MCAP0_MAGIC

_HEAD = struct.Struct("<BQ")  # opcode, record length
_MESSAGE = struct.Struct("<HIQ")  # channel id, sequence, log time
_CHUNK = struct.Struct("<QQQI")  # start, end, uncompressed size, crc


class RepairError(ValueError):
    """The file is not an MCAP file this module can repair (no magic, no header)."""


@dataclass
class _ChunkGroup:
    start: int
    length: int
    end: int  # end of the chunk and the message indexes that follow it
    compression: str
    compressed_size: int
    uncompressed_size: int
    start_ns: int
    end_ns: int
    indexes: dict[int, MessageIndex]  # computed from the chunk's content
    index_offsets: dict[int, int] = field(default_factory=dict)  # found after the chunk


@dataclass
class Repaired:
    """What the repaired file holds."""

    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    counts: dict[int, int]
    start_ns: int
    end_ns: int
    dropped_bytes: int  # bytes cut off the end (an incomplete record, an old summary)


def _chunk_group(pos: int, body: memoryview) -> tuple[_ChunkGroup, list]:
    """Parse one chunk record body; raises on a damaged chunk."""
    start_ns, end_ns, usize, crc = _CHUNK.unpack_from(body, 0)
    (clen,) = struct.unpack_from("<I", body, 28)
    compression = bytes(body[32:32 + clen]).decode()
    (dlen,) = struct.unpack_from("<Q", body, 32 + clen)
    data = body[40 + clen:40 + clen + dlen]
    if len(data) != dlen:
        raise ValueError("chunk data cut short")
    if compression:
        chunk = Chunk(compression, bytes(data), end_ns, start_ns, crc, usize)
        stream, _ = get_chunk_data_stream(chunk, validate_crc=True)
        data = memoryview(stream.read(usize))
    elif crc and zlib.crc32(data) != crc:
        raise ValueError("chunk CRC mismatch")
    records: list = []
    indexes: dict[int, MessageIndex] = {}
    off = 0
    while off < len(data):
        opcode, length = _HEAD.unpack_from(data, off)
        if off + 9 + length > len(data):
            raise ValueError("record overruns its chunk")
        if opcode == Opcode.MESSAGE:
            cid, _, log_ns = _MESSAGE.unpack_from(data, off + 9)
            indexes.setdefault(cid, MessageIndex(cid, [])).records.append((log_ns, off))
        elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
            stream = ReadDataStream(BytesIO(bytes(data[off + 9:off + 9 + length])))
            records.append((Schema if opcode == Opcode.SCHEMA else Channel).read(stream))
        off += 9 + length
    group = _ChunkGroup(pos, 9 + len(body), pos + 9 + len(body), compression, dlen, usize,
                        start_ns, end_ns, indexes)
    return group, records


def _scan(f, size: int) -> tuple[list[_ChunkGroup], dict, dict, int]:
    """Complete chunk groups, schemas, channels and the end of the verified data."""
    groups: list[_ChunkGroup] = []
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    f.seek(len(MCAP0_MAGIC))
    good = f.tell()
    while good + 9 <= size:
        opcode, length = _HEAD.unpack(f.read(9))
        if opcode in (Opcode.DATA_END, Opcode.FOOTER) or good + 9 + length > size:
            break
        body = memoryview(f.read(length))
        if opcode == Opcode.CHUNK:
            try:
                group, records = _chunk_group(good, body)
            except Exception:  # noqa: BLE001 - any damage ends the verified data
                break
            groups.append(group)
            for rec in records:
                (schemas if isinstance(rec, Schema) else channels)[rec.id] = rec
        elif opcode == Opcode.MESSAGE_INDEX and groups:
            (cid,) = struct.unpack_from("<H", body, 0)
            groups[-1].index_offsets[cid] = good
            groups[-1].end = good + 9 + length
        elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
            rec = (Schema if opcode == Opcode.SCHEMA else Channel).read(
                ReadDataStream(BytesIO(bytes(body)))
            )
            (schemas if opcode == Opcode.SCHEMA else channels)[rec.id] = rec
        elif opcode == Opcode.MESSAGE:
            raise RepairError("unchunked MCAP files are not repaired")
        good += 9 + length
    return groups, schemas, channels, good


def repair(path: Path | str) -> Repaired:
    """Make ``path`` a complete, indexed MCAP file holding every complete chunk it had."""
    path = Path(path)
    with open(path, "r+b") as f:
        size = os.fstat(f.fileno()).st_size
        head = f.read(len(MCAP0_MAGIC) + 9)
        if len(head) < len(MCAP0_MAGIC) + 9 or head[:8] != MCAP0_MAGIC or head[8] != Opcode.HEADER:
            raise RepairError(f"{path}: not an MCAP file with a header")
        groups, schemas, channels, good = _scan(f, size)
        builder = RecordBuilder()
        if groups and set(groups[-1].index_offsets) != set(groups[-1].indexes):
            last = groups[-1]  # the chunk is complete, its message indexes are not: rewrite
            good = last.start + last.length
            last.index_offsets = {}
            for cid, index in sorted(last.indexes.items()):
                last.index_offsets[cid] = good + builder.count
                index.write(builder)
            last.end = good + builder.count
        f.truncate(good)
        f.seek(good)
        DataEnd(0).write(builder)
        f.write(builder.end())
        summary_start = f.tell()
        counts: dict[int, int] = defaultdict(int)
        for g in groups:
            for cid, index in g.indexes.items():
                counts[cid] += len(index.records)
        start_ns = min((g.start_ns for g in groups), default=0)
        end_ns = max((g.end_ns for g in groups), default=0)
        summary, offsets = RecordBuilder(), []
        sections = (
            (Opcode.SCHEMA, list(schemas.values())),
            (Opcode.CHANNEL, list(channels.values())),
            (Opcode.STATISTICS, [Statistics(
                message_count=sum(counts.values()), schema_count=len(schemas),
                channel_count=len(channels), attachment_count=0, metadata_count=0,
                chunk_count=len(groups), message_start_time=start_ns,
                message_end_time=end_ns, channel_message_counts=dict(counts),
            )]),
            (Opcode.CHUNK_INDEX, [ChunkIndex(
                message_start_time=g.start_ns, message_end_time=g.end_ns,
                chunk_start_offset=g.start, chunk_length=g.length,
                message_index_offsets=dict(g.index_offsets),
                message_index_length=g.end - g.start - g.length,
                compression=g.compression, compressed_size=g.compressed_size,
                uncompressed_size=g.uncompressed_size,
            ) for g in groups]),
        )
        for opcode, records in sections:
            begin = summary.count
            for rec in records:
                rec.write(summary)
            offsets.append(SummaryOffset(opcode, summary_start + begin, summary.count - begin))
        offset_start = summary_start + summary.count
        for offset in offsets:
            offset.write(summary)
        data = summary.end()
        crc = zlib.crc32(_HEAD.pack(Opcode.FOOTER, 20) + struct.pack("<QQ", summary_start,
                                                                     offset_start),
                         zlib.crc32(data))
        f.write(data)
        Footer(summary_start, offset_start, crc).write(builder)
        f.write(builder.end() + MCAP0_MAGIC)
        f.flush()
        os.fsync(f.fileno())
    return Repaired(schemas, channels, dict(counts), start_ns, end_ns, size - good)
