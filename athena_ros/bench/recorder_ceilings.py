"""The ceilings beside each ``bench recorder`` run: how fast the recorder's writer and the disk go.

The mcap writer the recorder uses (:class:`~athena_ros.episodes.mcap_bag.BagFile`, flushed
every 0.2 s as the recorder flushes) in this process, into the page cache and through fsync,
and the disk itself (8 MiB writes + fsync), on camera-sized messages: what no recorder on this
machine could beat. Each file is deleted once measured.
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path


def measure_ceilings(work: Path, megabytes: int) -> dict:
    """MB/s of the recorder's writer (BagFile, flushed every 0.2 s) in-process, and of the disk
    (8 MiB writes + fsync), for ``megabytes`` of camera-sized messages."""
    from athena_ros.episodes.mcap_bag import BagFile
    from athena_ros.episodes.topics import reliable_qos
    from athena_ros.episodes.writer import TYPESTORE

    frame = os.urandom(480 * 640 * 3 + 64)
    n = max(1, megabytes * 1_000_000 // len(frame))
    path = work / "ceiling_bag"
    shutil.rmtree(path, ignore_errors=True)
    bag = BagFile(path, TYPESTORE)
    bag.open()
    index = bag.add_topic("/cam_high", "sensor_msgs/msg/Image", [reliable_qos()])
    t0 = last = time.monotonic()
    for k in range(n):
        bag.write(index, k, frame)
        if time.monotonic() - last > 0.2:
            bag.flush()
            last = time.monotonic()
    written = n * len(frame) / 1e6
    writer = written / (time.monotonic() - t0)  # into the page cache
    bag.finish({})  # fsync: through to the disk
    writer_fsync = written / (time.monotonic() - t0)
    shutil.rmtree(path)
    block = os.urandom(8 << 20)
    target = work / "ceiling_disk"
    t0 = time.monotonic()
    with open(target, "wb") as f:
        for _ in range(max(1, megabytes // 8)):
            f.write(block)
        f.flush()
        os.fsync(f.fileno())
    disk = max(1, megabytes // 8) * len(block) / 1e6 / (time.monotonic() - t0)
    target.unlink()
    return {"mcap_writer_MB_per_s": round(writer), "mcap_writer_fsync_MB_per_s":
            round(writer_fsync), "disk_MB_per_s": round(disk),
            "megabytes": megabytes}
