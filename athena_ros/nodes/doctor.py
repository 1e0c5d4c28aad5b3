"""The checks of a live graph's recorded and subscribed topics, and the fix (``athena-ros doctor``).

For each topic (``--topics``, else every topic some node other than this one subscribes to):
its publishers (node, QoS: reliability, history depth, durability, from
``get_publishers_info_by_topic``), then, measured over ``--seconds`` with the DDS settings our
nodes use (the shipped profile, as the recorder), the rate, the loss (sequence gaps) and the
latency (DDS source timestamp to reception) percentiles, and the frames each publisher dropped
per second, counted from the header stamps of a steady stream (what its own writer drops gets
no sequence number: :mod:`~athena_ros.episodes.recording_stamps`, as the recorder counts it).
rclpy does not tell which transport a
remote participant uses, but Fast DDS puts the writer's process id in its GUID: for a
publisher on this machine, :func:`process_dds` reads that process's DDS settings
(``FASTRTPS_DEFAULT_PROFILES_FILE``, ``FASTDDS_BUILTIN_TRANSPORTS``) and the shared-memory
segments it maps. Frames larger than the stock 512 KiB segment are fragmented through it; with
the recorder writing, the segment fills, and every topic of that process (joint states and
``/action`` too) waits for retransmissions: seconds late, and lost. The fix is one line in that
driver's launch: ``FASTRTPS_DEFAULT_PROFILES_FILE`` pointing at the shipped
``config/fastdds_drivers.xml`` (README "Recording an ALOHA"). Exit status 0 when every topic is
fine, 1 when one is not.
"""

from __future__ import annotations

import functools
import os
import time
from dataclasses import dataclass, field

from athena_ros.episodes.recording_stamps import (
    count_from_stamps,
    has_header,
    header_stamp_ns,
    same_clock,
)
from athena_ros.episodes.watch import SequenceTracker, percentiles_ms

#: Messages larger than the stock Fast DDS shared-memory segment (512 KiB) cannot pass whole.
STOCK_SEGMENT = 512 * 1024
CONTROL_DEFAULT = ("/follower_left/joint_states", "/follower_right/joint_states", "/action")
PROFILE = "config/fastdds_drivers.xml"


@dataclass
class TopicCheck:
    """What was seen of one topic."""

    topic: str
    type_name: str
    publishers: list[str] = field(default_factory=list)  # "node (reliable, volatile)"
    stock: list[str] = field(default_factory=list)  # publisher nodes on stock SHM settings
    processes: list[str] = field(default_factory=list)  # what this machine tells of them
    latencies: list[int] = field(default_factory=list)
    sizes: list[int] = field(default_factory=list)
    lost: int = 0
    first: float = 0.0
    last: float = 0.0
    stamps: list[int] = field(default_factory=list)  # header stamps (steady streams' drops)
    offsets: list[int] = field(default_factory=list)  # source timestamp - header stamp

    def drops(self) -> tuple[int, float] | None:
        """(frames missing between the first and last header stamp, seconds they span), or
        None where the stamps tell nothing (no header, another clock, not a steady rate)."""
        if not self.stamps or not same_clock(self.offsets):
            return None
        first, last = min(self.stamps), max(self.stamps)
        count = count_from_stamps(self.stamps, first, last, first, last)
        return None if count is None else (count.lost, (last - first) / 1e9)

    def rate_hz(self) -> float:
        span = self.last - self.first
        return (len(self.sizes) - 1) / span if len(self.sizes) > 1 and span > 0 else 0.0

    def on_message(self, sequences: SequenceTracker, data: bytes, info: dict) -> None:
        self.lost += sequences.observe(self.topic, int(info.get("publication_sequence_number", 0)))
        now = time.monotonic()
        self.first = self.first or now
        self.last = now
        source = int(info.get("source_timestamp") or 0)
        received = int(info.get("received_timestamp") or 0)
        if source and received:
            self.latencies.append(received - source)
        self.sizes.append(len(data))
        if has_header(self.type_name) and (stamp := header_stamp_ns(data)):
            self.stamps.append(stamp)
            if source and len(self.offsets) < 64:
                self.offsets.append(source - stamp)


def diagnose(check: TopicCheck, control: set[str], warn_ms: float,
             large_nodes: set[str]) -> list[str]:
    """The problems of one topic and their fix (empty: fine). ``large_nodes``: publisher nodes
    of messages larger than the stock shared-memory segment."""
    if not check.publishers:
        return ["no publisher"]
    if not check.sizes:
        return ["no message arrived in the window (a QoS mismatch, or the publisher stalled)"]
    p99 = percentiles_ms(check.latencies).get("p99", 0.0)
    problems = []
    if check.topic in control and p99 > warn_ms:
        problems.append(f"latency p99 {p99:g} ms > {warn_ms:g} ms")
    if check.lost:
        problems.append(f"{check.lost} lost")
    if (drops := check.drops()) and drops[0]:
        nodes = ", ".join(sorted({p.split(" (")[0] for p in check.publishers}))
        problems.append(f"{nodes} dropped {drops[0] / max(drops[1], 1e-9):.1f} frames/s itself "
                        f"({drops[0]} missing between the header stamps in {drops[1]:.1f} s; "
                        "no sequence gap shows them)")
    if check.topic in control and any("best_effort" in p for p in check.publishers):
        problems.append("a control topic published best effort: losses are not retransmitted")
    risky = sorted(set(check.stock) & large_nodes)
    if risky and not problems:
        problems.append(f"{', '.join(risky)} sends frames larger than its stock 512 KiB "
                        "shared-memory segment: late and lost once the recorder writes")
    if problems:
        nodes = sorted({p.split(" (")[0] for p in check.publishers} & large_nodes) or sorted(
            large_nodes)
        if nodes:
            problems.append(f"fix: in the launch of {', '.join(nodes)} set "
                            f"FASTRTPS_DEFAULT_PROFILES_FILE=<athena_ros share>/{PROFILE} "
                            "(large frames through the stock 512 KiB shared-memory segment "
                            "hold up every topic of that process)")
        else:
            problems.append("no large messages on the graph: the publisher or this machine is "
                            "short of CPU (see `uptime`)")
    return problems


def _qos_text(info) -> str:
    q = info.qos_profile  # remote endpoints tell no history depth
    return f"{info.node_name} ({q.reliability.name.lower()}, {q.durability.name.lower()})"


def process_dds(gid: bytes) -> tuple[str, bool]:
    """What this machine tells of the process of a Fast DDS endpoint ``gid`` (its GUID prefix
    holds the process id's low 16 bits at bytes 4-5): a description of its DDS settings and
    whether they are the stock shared-memory ones. ("", False) when no such local process."""
    if len(gid) < 6 or gid[:2] != b"\x01\x0f":  # not Fast DDS
        return "", False
    low = int.from_bytes(gid[4:6], "little")
    for pid in sorted(int(p) for p in os.listdir("/proc") if p.isdigit()):
        if pid & 0xFFFF != low:
            continue
        try:
            with open(f"/proc/{pid}/maps") as f:
                shm = {line.split()[-1] for line in f if "/dev/shm/fastrtps_" in line
                       and "_port" not in line and not line.rstrip().endswith("_el")}
            with open(f"/proc/{pid}/environ", "rb") as f:
                env = dict(e.split(b"=", 1) for e in f.read().split(b"\0") if b"=" in e)
        except OSError:
            continue
        if not shm and b"AMENT_PREFIX_PATH" not in env:
            continue
        sizes = sorted({os.path.getsize(s) for s in shm if os.path.exists(s)})
        profile = env.get(b"FASTRTPS_DEFAULT_PROFILES_FILE", b"").decode() or "unset"
        builtin = env.get(b"FASTDDS_BUILTIN_TRANSPORTS", b"").decode() or "unset"
        stock = profile == "unset" and builtin in ("unset", "DEFAULT", "LARGE_DATA") and any(
            s < 2 * STOCK_SEGMENT for s in sizes)
        segs = ", ".join(f"{s / 2**20:.1f} MiB" for s in sizes) or "none"
        return (f"pid {pid}: FASTRTPS_DEFAULT_PROFILES_FILE {profile}, "
                f"FASTDDS_BUILTIN_TRANSPORTS {builtin}, shared-memory segments mapped: {segs}"
                + (" (stock)" if stock else "")), stock
    return "", False


def _publishers_named(node, topics) -> bool:
    """Every topic has publishers, each with its node's name: a publisher's endpoint can be
    discovered before the node information its process sends (named _NODE_NAME_UNKNOWN_)."""
    pubs = [node.get_publishers_info_by_topic(t) for t in topics]
    return all(pubs) and all(p.node_name != "_NODE_NAME_UNKNOWN_" for ps in pubs for p in ps)


def _topics(node, wanted: list[str]) -> dict[str, str]:
    """Topic -> type of ``wanted``, or of every topic another node subscribes to."""
    types = {name: kinds[0] for name, kinds in node.get_topic_names_and_types() if kinds}
    if wanted:
        return {t: types.get(t, "") for t in wanted}
    me = node.get_name()
    out = {}
    for name, type_name in types.items():
        if name in ("/rosout", "/parameter_events") or name.startswith("/doctor"):
            continue
        subs = [s for s in node.get_subscriptions_info_by_topic(name) if s.node_name != me]
        if subs:
            out[name] = type_name
    return out


def measure(topics: list[str], wait: float, seconds: float) -> list[TopicCheck]:
    """The checks of ``topics`` (empty: every topic another node subscribes to), after
    waiting at most ``wait`` s for their publishers and first messages, measured over
    ``seconds``."""
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from athena_ros.nodes.common import message_type, use_dds_profile

    use_dds_profile()  # measure with what the recorder uses
    rclpy.init(args=[])
    node = rclpy.create_node("athena_doctor")
    try:
        wanted = list(topics)
        deadline = time.monotonic() + wait
        while True:  # discovery: until the topics (and their publishers) are known
            rclpy.spin_once(node, timeout_sec=0.2)
            topics = _topics(node, wanted)
            if (topics and all(topics.values()) and _publishers_named(node, topics)) \
                    or time.monotonic() > deadline:
                break
        checks = {t: TopicCheck(t, ty) for t, ty in topics.items()}
        sequences = SequenceTracker()
        for topic, check in checks.items():
            pubs = node.get_publishers_info_by_topic(topic)
            check.publishers = [_qos_text(p) for p in pubs]
            for p in pubs:
                where, stock = process_dds(bytes(p.endpoint_gid))
                if where:
                    check.processes.append(f"{p.node_name}: {where}")
                if stock:
                    check.stock.append(p.node_name)
            if not check.type_name or not pubs:
                continue
            reliable = all(p.qos_profile.reliability == ReliabilityPolicy.RELIABLE for p in pubs)
            qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE if reliable
                             else ReliabilityPolicy.BEST_EFFORT)
            node.create_subscription(message_type(check.type_name), topic,
                                     functools.partial(check.on_message, sequences), qos,
                                     raw=True)
        first = time.monotonic() + wait
        while not any(c.sizes for c in checks.values()) and time.monotonic() < first:
            rclpy.spin_once(node, timeout_sec=0.05)
        for c in checks.values():  # the window starts now
            c.latencies, c.sizes, c.lost, c.first, c.stamps = [], [], 0, 0.0, []
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.05)
        return list(checks.values())
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def report(checks: list[TopicCheck], control: set[str], warn_ms: float) -> tuple[list[str], int]:
    """The lines that describe each topic, its publishers and its problems with their fix, and
    how many topics have a problem."""
    large = {p.split(" (")[0] for c in checks if c.sizes and max(c.sizes) > STOCK_SEGMENT
             for p in c.publishers}
    lines, bad = [], 0
    for c in sorted(checks, key=lambda c: c.topic):
        lat = percentiles_ms(c.latencies)
        size = f"{max(c.sizes) / 1024:.0f} KiB" if c.sizes else "-"
        lines.append(f"{c.topic} [{c.type_name or '?'}] {c.rate_hz():.1f} Hz, {size}, latency "
                     + (f"p50 {lat['p50']:g} / p99 {lat['p99']:g} / max {lat['max']:g} ms"
                        if lat else "-") + f", {c.lost} lost")
        lines += [f"    published by {p}" for p in c.publishers]
        drops = c.drops()
        if drops is not None:
            lines.append(f"    dropped by its publisher: {drops[0] / max(drops[1], 1e-9):.1f} "
                         f"frames/s ({drops[0]} missing between the header stamps in "
                         f"{drops[1]:.1f} s)")
        lines += [f"    process of {p}" for p in c.processes]
        problems = diagnose(c, control, warn_ms, large)
        bad += bool(problems)
        lines += [f"    {'FIX' if line.startswith('fix:') else 'PROBLEM'}: "
                  f"{line.removeprefix('fix: ')}" for line in problems]
    return lines, bad
