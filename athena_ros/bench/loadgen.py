"""ALOHA sensor load generator for ``bench recorder`` (its own process, its own node).

Publishes pre-serialized messages: 4 cameras (``/cam_high`` ``/cam_low`` ``/cam_left_wrist``
``/cam_right_wrist``, rgb8) at ``--rate`` Hz, both follower joint states and ``/action`` at
``--control-hz``. Every message carries its sequence number (per topic, from 0) as a fixed-width
``header.frame_id`` and its publication time in ``header.stamp``, patched into a CDR template,
so the bench can tell from the bag alone which messages were lost and how late each arrived.
Writes, per topic, how many were published and the publication time of each (JSON, ``--out``).

A camera driver whose writer drops frames itself (before its middleware numbers them) is
``--drop-frames``: that fraction of each camera's frames, and every frame within each
``--drop-window``, is stamped and skipped, not published (their stamps under
``writer_dropped``).
A publisher that stops when the operator ends the demo is ``--stop-file``: once that file
exists it publishes ``--linger`` seconds more, then stops. ``--remap FROM:=TO`` publishes a
topic under another name (ROS remapping; the output file keeps FROM), for a relay to carry it.

Its DDS settings are the bench's ``--publishers`` (:func:`publisher_env`): ``stock`` (what a
camera driver's launch gives it: Jazzy's Fast DDS defaults), ``profile`` (the shipped
``config/fastdds_shm.xml``), ``drivers`` (``config/fastdds_drivers.xml``), ``large_data``
(``FASTDDS_BUILTIN_TRANSPORTS=LARGE_DATA``) or a profile XML file.

    python -m athena_ros.bench.loadgen --rate 30 --qos reliable --seconds 20 --out pub.json
"""

from __future__ import annotations

import argparse
import json
import os
import random
import struct
import sys
import time

CAMERAS = ("/cam_high", "/cam_low", "/cam_left_wrist", "/cam_right_wrist")
CONTROL = ("/follower_left/joint_states", "/follower_right/joint_states", "/action")
SEQ_DIGITS = 10
#: ``--publishers`` presets besides a profile XML file; the shipped profiles they name.
PUBLISHERS = ("stock", "profile", "drivers", "large_data")
SHIPPED = {"profile": "fastdds_shm.xml", "drivers": "fastdds_drivers.xml"}
DDS_ENV = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE",
           "FASTDDS_BUILTIN_TRANSPORTS", "RMW_FASTRTPS_USE_QOS_FROM_XML")


def publisher_env(env: dict[str, str], publishers: str) -> dict[str, str]:
    """``env`` with the publishers' DDS settings: ``stock`` (no profile, no transport
    variable: Jazzy's defaults, as a driver's launch file leaves them), ``profile`` (the
    nodes' shared-memory-only profile), ``drivers`` (the profile for drivers' launch files:
    config/fastdds_drivers.xml), ``large_data`` (stock plus
    ``FASTDDS_BUILTIN_TRANSPORTS=LARGE_DATA``) or the path of a Fast DDS profile XML file.
    ValueError for anything else."""
    out = {k: v for k, v in env.items() if k not in DDS_ENV}
    out["ATHENA_DDS_PROFILE"] = "off"  # our nodes' own default (use_dds_profile) stays off
    if publishers == "stock":
        return out
    if publishers == "large_data":
        return {**out, "FASTDDS_BUILTIN_TRANSPORTS": "LARGE_DATA"}
    if publishers in SHIPPED:
        from athena_ros.nodes.common import DDS_PROFILE_ENV, shipped_dds_profile

        path = shipped_dds_profile(SHIPPED[publishers])
        if path is None:
            raise ValueError(f"the DDS profile config/{SHIPPED[publishers]} is not installed")
        return {**out, DDS_PROFILE_ENV: path}
    if publishers.endswith(".xml") and os.path.isfile(publishers):
        return {**out, "FASTRTPS_DEFAULT_PROFILES_FILE": os.path.abspath(publishers)}
    raise ValueError(f"--publishers must be one of {', '.join(PUBLISHERS)} or a profile XML "
                     f"file, got {publishers!r}")


def header_stamp_ns(cdr: bytes | memoryview) -> int:
    """``header.stamp`` of a CDR message whose first field is a std_msgs/Header."""
    sec, nanosec = struct.unpack_from("<iI", cdr, 4)
    return sec * 1_000_000_000 + nanosec


def frame_seq(cdr: bytes | memoryview) -> int:
    """The sequence number a load-generator message carries (header.frame_id), -1 if none."""
    (size,) = struct.unpack_from("<I", cdr, 12)
    text = bytes(cdr[16:16 + size - 1])
    return int(text) if size - 1 == SEQ_DIGITS and text.isdigit() else -1


def _templates(height: int, width: int, cameras: int = 4) -> dict[str, bytearray]:
    """CDR templates (rosbags' serializer: exact sizes; rclpy's serialize_message pads)."""
    import numpy as np

    from athena_ros.episodes.topics import JOINT_NAMES, LEFT_JOINT_NAMES, RIGHT_JOINT_NAMES
    from athena_ros.episodes.writer import TYPESTORE as ts

    def header():
        return ts.types["std_msgs/msg/Header"](
            stamp=ts.types["builtin_interfaces/msg/Time"](sec=0, nanosec=0),
            frame_id="0" * SEQ_DIGITS)

    pixels = np.random.default_rng(0).integers(0, 255, height * width * 3, dtype=np.uint8)
    image = ts.types["sensor_msgs/msg/Image"](
        header=header(), height=height, width=width, encoding="rgb8", is_bigendian=0,
        step=width * 3, data=pixels)
    out = {cam: bytearray(ts.serialize_cdr(image, "sensor_msgs/msg/Image"))
           for cam in CAMERAS[:cameras]}
    empty = np.zeros(0)
    for topic, names in zip(CONTROL, (LEFT_JOINT_NAMES, RIGHT_JOINT_NAMES, JOINT_NAMES),
                            strict=True):
        msg = ts.types["sensor_msgs/msg/JointState"](
            header=header(), name=list(names), position=np.full(len(names), 0.1),
            velocity=empty, effort=empty)
        out[topic] = bytearray(ts.serialize_cdr(msg, "sensor_msgs/msg/JointState"))
    return out


def _patch(template: bytearray, seq: int, now_ns: int) -> bytes:
    struct.pack_into("<iI", template, 4, now_ns // 1_000_000_000, now_ns % 1_000_000_000)
    template[16:16 + SEQ_DIGITS] = b"%010d" % seq
    return bytes(template)


def _write(out: str, published: dict, dropped: dict, late: float, seconds: float) -> None:
    with open(out, "w", encoding="utf8") as f:
        json.dump({"published": published, "writer_dropped": dropped, "max_late_s": late,
                   "seconds": seconds}, f)


def _parser() -> argparse.ArgumentParser:
    """The load generator's command line."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate", type=float, default=30.0, help="camera rate (Hz)")
    ap.add_argument("--control-hz", type=float, default=50.0, help="joint states and /action")
    ap.add_argument("--qos", choices=("reliable", "sensor_data"), default="reliable",
                    help="camera QoS (control topics are always reliable)")
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--cameras", type=int, default=4, choices=range(5),
                    help="how many of the 4 cameras publish")
    ap.add_argument("--wait-subscribers", type=int, default=1,
                    help="wait until every topic has this many subscribers")
    ap.add_argument("--out", required=True, help="JSON with what was published")
    ap.add_argument("--drop-frames", type=float, default=0.0,
                    help="fraction of camera frames the writer drops itself (not published)")
    ap.add_argument("--drop-window", action="append", default=[],
                    help="FROM:TO seconds (TO empty: to the end) in which the writer drops "
                    "every camera frame; repeatable")
    ap.add_argument("--stop-file", default="",
                    help="stop --linger seconds after this file appears (the stop request)")
    ap.add_argument("--linger", type=float, default=0.3)
    ap.add_argument("--remap", action="append", default=[], metavar="FROM:=TO",
                    help="publish topic FROM as TO (ROS remapping); repeatable")
    ap.add_argument("--ack-wait", type=float, default=10.0,
                    help="at the end, wait at most this long for every subscriber's "
                    "acknowledgement (0: exit 1 s after the last message; below 0: exit at "
                    "once, as a killed process: what is in flight then is lost)")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)

    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

    from athena_ros.nodes.common import CONTROL as CONTROL_QOS
    from athena_ros.nodes.common import use_dds_profile

    use_dds_profile()
    rclpy.init(args=["--ros-args", *(a for r in args.remap for a in ("-r", r))])
    node = rclpy.create_node("athena_loadgen")
    cam_qos = (QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
               if args.qos == "reliable" else qos_profile_sensor_data)
    from sensor_msgs.msg import Image, JointState

    templates = _templates(args.height, args.width, args.cameras)
    pubs = {t: node.create_publisher(Image if t in CAMERAS else JointState, t,
                                     cam_qos if t in CAMERAS else CONTROL_QOS)
            for t in templates}
    deadline = time.monotonic() + 30
    while any(p.get_subscription_count() < args.wait_subscribers for p in pubs.values()):
        if time.monotonic() > deadline:
            print("loadgen: no subscribers", file=sys.stderr)
            return 1
        time.sleep(0.05)
    time.sleep(0.5)  # let matching settle on both sides
    print("publishing", flush=True)
    published = {t: [] for t in pubs}
    dropped = {t: [] for t in pubs if t in CAMERAS}
    drops = random.Random(0)
    windows = [(float(a), float(b) if b else float("inf"))
               for a, b in (w.split(":") for w in args.drop_window)]
    periods = {t: 1.0 / (args.rate if t in CAMERAS else args.control_hz) for t in pubs}
    start = time.monotonic()
    due = dict.fromkeys(pubs, start)
    end = start + args.seconds
    late = 0.0
    checked = start
    while True:
        topic = min(due, key=due.get)
        when = due[topic]
        if args.stop_file and when - checked >= 0.01:  # the operator ended the demo
            checked = when
            if end > when + args.linger and os.path.exists(args.stop_file):
                end = when + args.linger
        if when >= end:
            break
        wait = when - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        else:
            late = max(late, -wait)
        now_ns = time.time_ns()
        seq = len(published[topic])  # an index into published: the truth reads it back
        if topic in dropped and (drops.random() < args.drop_frames or any(
                a <= when - start < b for a, b in windows)):
            dropped[topic].append(now_ns)  # the writer's own drop: never reaches DDS
        else:
            pubs[topic].publish(_patch(templates[topic], seq, now_ns))
            published[topic].append(now_ns)
        due[topic] = when + periods[topic]
    # Reliable delivery of the tail: a driver's process outlives the episode, so stay until
    # every subscriber has acknowledged (a slow transport can be seconds behind).
    from rclpy.duration import Duration

    if args.ack_wait < 0:
        _write(args.out, published, dropped, late, args.seconds)
        os._exit(0)  # no goodbye: the writers' unsent history dies with the process
    time.sleep(1.0)
    for pub in pubs.values() if args.ack_wait > 0 else ():
        pub.wait_for_all_acked(Duration(seconds=args.ack_wait))
    _write(args.out, published, dropped, late, args.seconds)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
