"""``athena-ros doctor``: check a live graph's recorded and subscribed topics, and say the fix
(:mod:`athena_ros.nodes.doctor`). Exit status 0 when every topic is fine, 1 when one is not."""

from __future__ import annotations

import argparse

from athena_ros.nodes.doctor import CONTROL_DEFAULT


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--topics", default="",
                        help="comma-separated topics (default: every topic another node "
                        "subscribes to, e.g. the recorder's)")
    parser.add_argument("--control", default=",".join(CONTROL_DEFAULT),
                        help="control topics: late past --warn-ms is a problem")
    parser.add_argument("--seconds", type=float, default=3.0, help="measurement window")
    parser.add_argument("--wait", type=float, default=10.0,
                        help="seconds to wait for the topics' publishers and first messages")
    parser.add_argument("--warn-ms", type=float, default=50.0,
                        help="control topics' latency p99 threshold (the recorder's "
                        "latency_warn_ms)")


def run(args: argparse.Namespace) -> int:
    from athena_ros.nodes.doctor import measure, report

    checks = measure([t for t in args.topics.split(",") if t], args.wait, args.seconds)
    if not checks:
        print("athena-ros doctor: no recorded or subscribed topic found on the graph "
              "(ROS_DOMAIN_ID, ROS_AUTOMATIC_DISCOVERY_RANGE?); name them with --topics")
        return 1
    lines, bad = report(checks, {t for t in args.control.split(",") if t}, args.warn_ms)
    for line in lines:
        print(line)
    print(f"athena-ros doctor: {len(checks) - bad} of {len(checks)} topics fine "
          f"({args.seconds:g} s measured)")
    return 1 if bad else 0
