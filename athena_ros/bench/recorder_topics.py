"""Reading ``bench recorder`` runs: per-topic truth from the bag itself, and the tables.

The load generator stamps every message's ``header.stamp`` with its publication time and
carries its sequence number in ``header.frame_id`` (:mod:`athena_ros.bench.loadgen`); the bag
(read with the mcap library) holds each message with the recorder's reception time as its log
time. So per topic: which published messages are missing (lost), and how long each kept one
took from publication to the recorder (latency percentiles), beside what the recorder itself
wrote into ``custom_data`` (``athena.lost.<topic>``, ``athena.latency_ms.<topic>``).
"""

from __future__ import annotations

import json
from pathlib import Path

from athena_ros.episodes.watch import percentiles_ms

from . import common

CONTROL = ("/follower_left/joint_states", "/follower_right/joint_states", "/action")
#: A message published this long before the stop request must be in the bag.
MARGIN_NS = 20_000_000


def read_bag(path: Path) -> tuple[dict[str, list[int]], dict[str, list[int]], dict[str, str], int]:
    """Sequence numbers and latencies (ns, header stamp -> log time) per topic, custom_data
    and payload bytes of a recorded bag."""
    from mcap.reader import make_reader

    from athena_ros.bench.loadgen import frame_seq, header_stamp_ns
    from athena_ros.episodes.labels import read_metadata
    from athena_ros.episodes.mcap_bag import mcap_path

    seqs: dict[str, list[int]] = {}
    latency: dict[str, list[int]] = {}
    size = 0
    with open(mcap_path(path), "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            seqs.setdefault(channel.topic, []).append(frame_seq(message.data))
            latency.setdefault(channel.topic, []).append(
                message.log_time - header_stamp_ns(message.data))
            size += len(message.data)
    return seqs, latency, dict(read_metadata(path).get("custom_data") or {}), size


def topic_truth(published: dict[str, list[int]], seqs: dict[str, list[int]],
                latency: dict[str, list[int]], custom: dict[str, str], request_ns: int,
                writer_dropped: dict[str, list[int]] | None = None) -> dict:
    """Per topic: published before the stop request (less :data:`MARGIN_NS`), recorded, lost;
    lost within the episode's own span (``athena.start_ns`` .. ``athena.stop_ns``, the
    recorder's clock) with the frames the publisher's writer dropped there (``writer_dropped``),
    which is what its ``athena.lost.<topic>`` counts (by ``athena.lost_method.<topic>``);
    latency percentiles."""
    start = int(custom.get("athena.start_ns", "0"))
    stop = int(custom.get("athena.stop_ns", str(request_ns)))
    out = {}
    for topic, times in published.items():
        expected = {k for k, t in enumerate(times) if t <= request_ns - MARGIN_NS}
        in_span = {k for k, t in enumerate(times) if start <= t <= stop}
        got = set(seqs.get(topic, []))
        dropped = sum(start <= t <= stop for t in (writer_dropped or {}).get(topic, []))
        last = max((times[k] for k in got if 0 <= k < len(times)), default=request_ns)
        own = custom.get(f"athena.latency_ms.{topic}")
        out[topic] = {
            "published": len(expected), "recorded": len(got & expected),
            "lost": len(expected - got), "lost_in_span": len(in_span - got) + dropped,
            "writer_dropped_in_span": dropped,
            "recorder_reported_lost": int(custom.get(f"athena.lost.{topic}", "0")),
            "recorder_method": custom.get(f"athena.lost_method.{topic}", "-"),
            "recorded_after_request_ms": round(max(0, last - request_ns) / 1e6, 1),
            "out_of_order": sum(b < a for a, b in zip(seqs.get(topic, []),
                                                      seqs.get(topic, [])[1:], strict=False)),
            "latency_ms": percentiles_ms(latency.get(topic, [])),
            "recorder_latency_ms": json.loads(own) if own else {},
        }
    return out


def render_topics(runs: list[dict]) -> str:
    """One row per run and topic: loss (truth and the bag's count beside it, and which
    method gave the count) and latency."""
    rows = []
    for r in runs:
        for topic, t in r["topics"].items():
            lat, own = t.get("latency_ms") or {}, t.get("recorder_latency_ms") or {}
            truth = t.get("lost_in_span", "-")
            rows.append([
                r.get("publishers", "profile"), r["name"], topic, t["published"], t["lost"],
                truth, t["recorder_reported_lost"], t.get("recorder_method", "-"),
                "yes" if truth == t["recorder_reported_lost"] else "**no**",
                *(lat.get(k, "-") for k in ("p50", "p90", "p99", "max")), own.get("p99", "-"),
            ])
    return common.markdown_table(
        ["publishers", "run", "topic", "published", "lost (truth)", "lost in the episode's span "
         "(truth)", "the bag's count", "counted by", "equal", "latency p50 (ms)", "p90", "p99",
         "max", "recorder's own p99 (ms)"], rows)


def _beside_cell(r: dict) -> str:
    if not r["beside"]:
        return "-"
    c, t = r.get("beside_cycles") or {}, r.get("beside_threads") or {}
    return (f"{c.get('curate', '?')} / {c.get('train', '?')} (nice "
            f"{','.join(map(str, t.get('nice', [])))}, policy "
            f"{','.join(map(str, t.get('policy', [])))})")


def render(payload: dict) -> str:
    rows = []
    for r in payload["runs"]:
        t = r["topics"]
        cams = [v for k, v in t.items() if k.startswith("/cam")]
        pub = sum(c["published"] for c in cams)
        lost = sum(c["lost"] for c in cams)
        ctrl = " / ".join(f"{t[c]['lost']}" for c in CONTROL if c in t)
        rows.append([
            r.get("publishers", "profile"), r.get("recorder_dds", "profile"),
            f"{r['rate_hz']:g} Hz", r["qos"], "yes" if r["beside"] else "no",
            r.get("recorder_nice", 0),
            f"{lost} of {pub}", ctrl, t.get("/action", {}).get("recorder_reported_lost", "-"),
            r["MB_per_s"], r["recorder_cpu"], r["stop_s"],
            " / ".join(f"{x:g}" for x in r["loadavg"]), _beside_cell(r),
        ])
    table = common.markdown_table(
        ["publishers' DDS", "recorder's DDS", "cameras", "camera QoS",
         "curate + fine-tune beside", "recorder nice",
         "camera frames lost", "lost L/R joints / /action", "recorder's own /action lost",
         "MB/s kept", "recorder CPU (cores)", "stop_episode (s)", "load avg before / after",
         "beside: curations / fine-tunings done (threads' nice, policy)"], rows)
    c = payload.get("ceilings") or {}
    ceil = (f"\n\nCeilings in the same run ({c['megabytes']} MB): the recorder's writer "
            f"(mcap library, flushed every 0.2 s) in-process {c['mcap_writer_MB_per_s']} MB/s "
            f"({c.get('mcap_writer_fsync_MB_per_s', '-')} MB/s including the closing fsync); "
            f"the disk (8 MiB writes + fsync) {c['disk_MB_per_s']} MB/s.") if c else ""
    return (
        f"`{payload['command']}` ({payload['date']}, {payload['machine']}; "
        f"{payload['seconds']:g} s per run; {payload['note']})\n\n"
        "Lost = published at least 20 ms before the stop request and not in the bag (sequence "
        "numbers read back with the mcap library); control topics are reliable. The job beside "
        "(`athena_ros.bench.beside`) loops `athena-ros curate --method athena` (8 sim demos, 4 "
        "labeled rollouts, no feature cache) then `athena-ros train` (preset small, 300 steps) "
        "on the kept demos, 1 torch thread, niced as the curator/finetuner nodes; its threads' "
        "niceness and scheduling policy (0 normal, 3 batch, 5 idle) were read from /proc during "
        "the run.\n\n" + table + ceil + "\n\nPer topic (latency: header stamp, i.e. publication, "
        "to the recorder's reception as the bag's log time; the recorder's own p99, in "
        "`athena.latency_ms.<topic>`, is DDS source timestamp to reception):\n\n"
        + render_topics(payload["runs"])
    )
