"""One rosbag2 bag (metadata version 9, MCAP storage) written with the ``mcap`` library.

The hot path of the recorder: the mcap library's ``Writer`` (no compression, small chunks)
writes CDR bytes as they arrive; :meth:`BagFile.flush` ends the open chunk so that everything
written so far is a complete chunk on disk (crash safety without a second copy: see
:mod:`athena_ros.episodes.mcap_repair`). The file follows rosbags' and rosbag2's conventions
(profile ``ros2``, ``ros2msg`` schemas, ``cdr`` channels with ``offered_qos_profiles``
metadata, a ``rosbag2`` metadata record), so rosbags' ``AnyReader``, the mcap library and
``ros2 bag`` read it; ``metadata.yaml`` is written next to it at :meth:`BagFile.finish`.
"""

from __future__ import annotations

import io
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import yaml
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from rosbags.interfaces import Qos
from rosbags.rosbag2.metadata import dump_qos_v9
from rosbags.typesys.store import Typestore

PROFILE = "ros2"
LIBRARY = "athena_ros"
#: Chunk size: an image (900 KB) closes its own chunk; control messages are flushed by time.
CHUNK_SIZE = 256 * 1024
#: Bytes written between write-backs (:meth:`BagFile.flush`): synced, then dropped from the
#: page cache. 0: leave the pages to the kernel.
WRITEBACK_BYTES = 64 * 1024 * 1024


def mcap_path(bag_dir: Path) -> Path:
    """The storage file of a bag directory (rosbags' naming: ``<dir>/<dir>.mcap``)."""
    return bag_dir / f"{bag_dir.name}.mcap"


def qos_text(qos: Sequence[Qos]) -> str:
    """``offered_qos_profiles`` as the YAML string rosbag2 stores in channel metadata."""
    return yaml.safe_dump(dump_qos_v9(list(qos)), default_flow_style=False).strip()


@dataclass
class TopicInfo:
    """One connection of a bag and how many messages it has."""

    name: str
    msgtype: str
    qos: list[dict] = field(default_factory=list)  # dump_qos_v9 form
    rihs01: str = ""
    count: int = 0


def bag_metadata(
    file_name: str, topics: Sequence[TopicInfo], start_ns: int, end_ns: int,
    custom_data: Mapping[str, str],
) -> dict:
    """The ``rosbag2_bagfile_information`` mapping of metadata.yaml (version 9)."""
    count = sum(t.count for t in topics)
    duration = max(0, end_ns - start_ns) if count else 0
    start = start_ns if count else 0
    return {
        "version": 9,
        "storage_identifier": "mcap",
        "relative_file_paths": [file_name],
        "duration": {"nanoseconds": duration},
        "starting_time": {"nanoseconds_since_epoch": start},
        "message_count": count,
        "topics_with_message_count": [
            {
                "topic_metadata": {
                    "name": t.name, "type": t.msgtype, "serialization_format": "cdr",
                    "offered_qos_profiles": t.qos, "type_description_hash": t.rihs01,
                },
                "message_count": t.count,
            }
            for t in topics
        ],
        "compression_format": "",
        "compression_mode": "",
        "files": [{
            "path": file_name, "starting_time": {"nanoseconds_since_epoch": start},
            "duration": {"nanoseconds": duration}, "message_count": count,
        }],
        "custom_data": dict(custom_data) or None,
        "ros_distro": "jazzy",
    }


def write_metadata_yaml(bag_dir: Path, info: dict) -> None:
    """Write ``metadata.yaml`` atomically (temporary file, fsync, ``os.replace``)."""
    tmp = bag_dir / "metadata.yaml.tmp"
    with open(tmp, "w", encoding="utf8") as out:
        yaml.safe_dump({"rosbag2_bagfile_information": info}, out, sort_keys=False)
        out.flush()
        os.fsync(out.fileno())
    os.replace(tmp, bag_dir / "metadata.yaml")


class BagFile:
    """Write one bag directory: ``open()``, ``add_topic``, ``write``…, ``finish()``."""

    def __init__(self, bag_dir: Path, typestore: Typestore, chunk_size: int = CHUNK_SIZE,
                 writeback_bytes: int = WRITEBACK_BYTES):
        self.dir = Path(bag_dir)
        self.file = mcap_path(self.dir)
        self.typestore = typestore
        self.chunk_size = chunk_size
        self.writeback_bytes = writeback_bytes
        self._synced = 0  # file offset up to which the bag is on disk and out of the cache
        self.topics: list[TopicInfo] = []
        self._schemas: dict[str, int] = {}
        self._writer: McapWriter | None = None
        self._stream: io.BufferedWriter | None = None
        self.start_ns = 2**63 - 1
        self.end_ns = 0
        self.bytes = 0

    def open(self) -> None:
        """Create the directory (it must not exist) and start the MCAP file."""
        self.dir.mkdir()
        self._stream = open(self.file, "xb")  # noqa: SIM115 - closed by finish/abort
        self._writer = McapWriter(
            self._stream, chunk_size=self.chunk_size, compression=CompressionType.NONE
        )
        self._writer.start(profile=PROFILE, library=LIBRARY)

    def add_topic(
        self, topic: str, msgtype: str, qos: Sequence[Qos], msgdef: str | None = None,
        rihs01: str | None = None,
    ) -> int:
        """Register a connection; returns its index for :meth:`write`."""
        if msgdef is None or rihs01 is None:
            msgdef = self.typestore.generate_msgdef(msgtype, ros_version=2)[0]
            rihs01 = self.typestore.hash_rihs01(msgtype)
        schema = self._schemas.get(msgtype)
        if schema is None:
            schema = self._schemas[msgtype] = self._writer.register_schema(
                msgtype, "ros2msg", msgdef.encode()
            )
        self._writer.register_channel(
            topic, "cdr", schema, {"offered_qos_profiles": qos_text(qos)}
        )
        self.topics.append(TopicInfo(topic, msgtype, dump_qos_v9(list(qos)), rihs01))
        return len(self.topics) - 1

    def write(
        self, index: int, log_ns: int, data: bytes | memoryview, publish_ns: int = 0,
        sequence: int = 0,
    ) -> None:
        """Append one CDR message to connection ``index`` (channel id ``index + 1``)."""
        self._writer.add_message(
            index + 1, log_ns, data, publish_ns or log_ns, sequence & 0xFFFFFFFF
        )
        self.topics[index].count += 1
        self.start_ns = min(self.start_ns, log_ns)
        self.end_ns = max(self.end_ns, log_ns)
        self.bytes += len(data)

    def flush(self) -> None:
        """End the open chunk and hand everything written to the operating system; once
        ``writeback_bytes`` more have been written, sync them and drop them from the page cache.

        A recording of minutes at 100+ MB/s otherwise fills memory with its own pages, and
        the kernel reclaims and compacts memory inside other processes' allocations (direct
        reclaim): without this, 5-minute recordings at 30 and 50 Hz lost bursts of camera
        frames, 2-4 minutes in, while free memory stayed below 1 GB (RESULTS.md)."""
        self._writer.flush()
        end = self._stream.tell()
        if self.writeback_bytes and end - self._synced >= self.writeback_bytes:
            fd = self._stream.fileno()
            os.fdatasync(fd)
            os.posix_fadvise(fd, 0, end, os.POSIX_FADV_DONTNEED)
            self._synced = end

    def finish(self, custom_data: Mapping[str, str]) -> None:
        """Write the summary and footer, fsync, then metadata.yaml with ``custom_data``."""
        info = bag_metadata(self.file.name, self.topics, self.start_ns, self.end_ns, custom_data)
        self._writer.add_metadata(
            "rosbag2", {"serialized_metadata": yaml.safe_dump(info, sort_keys=False)}
        )
        self._writer.finish()
        self._stream.flush()
        fd = self._stream.fileno()
        os.fsync(fd)
        if self.writeback_bytes:
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        self._stream.close()
        self._writer = self._stream = None
        write_metadata_yaml(self.dir, info)

    def abort(self) -> None:
        """Close the file without a summary (errors ignored: the disk may be full)."""
        stream, self._stream, self._writer = self._stream, None, None
        if stream is not None:
            try:
                stream.close()
            except OSError:
                pass
