"""One-shot publisher for the CLI: a curation result onto a live graph."""

from __future__ import annotations

import os
import time

import rclpy
from athena_msgs.msg import CurationResult

from athena_ros.curation.job import CurationOutcome
from athena_ros.nodes.common import LATCHED
from athena_ros.nodes.curator import result_msg


def _publish_once(msg_type, topic: str, msg, qos, wait_s: float, hold_s: float) -> int:
    """Publish ``msg`` once a subscriber matched (or ``wait_s`` passed); returns the count."""
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    rclpy.init()
    try:
        node = rclpy.create_node("athena_cli")
        pub = node.create_publisher(msg_type, topic, qos)
        deadline = time.monotonic() + wait_s
        while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.1)
        if isinstance(msg, CurationResult):
            msg.header.stamp = node.get_clock().now().to_msg()
        pub.publish(msg)
        end = time.monotonic() + hold_s  # let reliable delivery finish before exiting
        while time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.1)
        return pub.get_subscription_count()
    finally:
        rclpy.shutdown()


def publish_result(outcome: CurationOutcome, topic: str = "/athena/retained_demos",
                   result_file: str = "") -> int:
    return _publish_once(CurationResult, topic, result_msg(outcome, None, result_file),
                         LATCHED, 5.0, 2.0)

