"""What every athena_ros node shares: QoS presets, diagnostics, message conversion, main()."""

from __future__ import annotations

import importlib
import logging
import os
import signal
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import rclpy
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.exceptions import ParameterException
from rclpy.executors import (
    ExternalShutdownException,
    MultiThreadedExecutor,
    SingleThreadedExecutor,
)
from rclpy.node import Node
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_sensor_data,
)
from sensor_msgs.msg import JointState

from athena_ros.episodes.topics import JOINT_NAMES, LEFT_JOINT_NAMES, RIGHT_JOINT_NAMES

#: /athena/episodes and /athena/retained_demos: late joiners get the latest state.
LATCHED = QoSProfile(
    depth=1,
    history=HistoryPolicy.KEEP_LAST,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
#: Control topics (joint states, actions): reliable, and a history deep enough that a busy
#: subscriber (the recorder on a loaded machine) catches up instead of losing messages.
CONTROL = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)


def events_qos(depth: int = 50) -> QoSProfile:
    """QoS of /athena/episodes: reliable, transient_local, the last ``depth`` events."""
    return QoSProfile(
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
    )


def qos_by_name(name: str) -> QoSProfile:
    """``reliable`` (CONTROL) or ``sensor_data`` (best effort) for topic QoS parameters."""
    if name == "reliable":
        return CONTROL
    if name == "sensor_data":
        return qos_profile_sensor_data
    raise ValueError(f"unknown QoS preset {name!r}: expected reliable or sensor_data")


def param_args(params: dict[str, object]) -> list[str]:
    """``-p name:=value`` command-line arguments (after ``--ros-args``) for ``params``."""
    args = []
    for key, value in params.items():
        if isinstance(value, bool):
            text = "true" if value else "false"
        elif isinstance(value, list | tuple):
            text = "[" + ",".join(f"'{v}'" if isinstance(v, str) else str(v) for v in value) + "]"
        else:
            text = str(value)
        args += ["-p", f"{key}:={text}"]
    return args


def message_type(type_name: str) -> type:
    """The rclpy class of ``pkg/msg/Name``; ValueError naming the type if it cannot load."""
    try:
        package, kind, name = type_name.split("/")
        return getattr(importlib.import_module(f"{package}.{kind}"), name)
    except (ValueError, ImportError, AttributeError) as exc:
        raise ValueError(f"unknown message type {type_name!r}: {exc}") from None


def to_time(stamp_ns: int) -> Time:
    return Time(sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000))


def to_ns(stamp: Time) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def action_from_msg(msg: JointState) -> np.ndarray:
    """14-D action in ALOHA order from a ``/action`` JointState; ValueError if malformed.

    Named joints are reordered into ALOHA order; an unnamed message must have 14 positions.
    """
    position = np.asarray(msg.position, dtype=np.float64)
    if msg.name:
        if sorted(msg.name) != sorted(JOINT_NAMES) or len(position) != len(msg.name):
            raise ValueError(
                f"action must name the 14 ALOHA joints once each with one position each, got "
                f"{len(msg.name)} names and {len(position)} positions"
            )
        order = {n: i for i, n in enumerate(msg.name)}
        position = position[[order[n] for n in JOINT_NAMES]]
    elif len(position) != len(JOINT_NAMES):
        raise ValueError(f"action must have 14 positions, got {len(position)}")
    if not np.all(np.isfinite(position)):
        raise ValueError("action has NaN or Inf positions")
    return position


def action_msg(action: np.ndarray, stamp_ns: int) -> JointState:
    msg = JointState(name=list(JOINT_NAMES), position=[float(x) for x in action])
    msg.header.stamp = to_time(stamp_ns)
    return msg


def arm_msgs(qpos: np.ndarray, qvel: np.ndarray, stamp_ns: int) -> tuple[JointState, JointState]:
    """Left and right follower JointStates (ALOHA names) of a 14-D state."""
    out = []
    for names, sl in ((LEFT_JOINT_NAMES, slice(0, 7)), (RIGHT_JOINT_NAMES, slice(7, 14))):
        msg = JointState(
            name=list(names),
            position=[float(x) for x in qpos[sl]],
            velocity=[float(x) for x in qvel[sl]],
        )
        msg.header.stamp = to_time(stamp_ns)
        out.append(msg)
    return out[0], out[1]


class Diagnostics:
    """Periodic ``/diagnostics`` status of one node plus counted, logged rejections."""

    def __init__(self, node: Node, period_s: float = 1.0) -> None:
        self._node = node
        self._pub = node.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.values: dict[str, object] = {}
        self.level = DiagnosticStatus.OK
        self.message = "ok"
        self.rejected = 0
        self.last_rejection = ""
        node.create_timer(period_s, self.publish)

    def reject(self, reason: str) -> None:
        """Log a rejected input with its reason and report it at once."""
        self.rejected += 1
        self.last_rejection = reason
        self._node.get_logger().warning(f"rejected: {reason}")
        self.publish(level=DiagnosticStatus.WARN, message=f"rejected: {reason}")

    def publish(self, level: bytes | None = None, message: str | None = None) -> None:
        values = {**self.values, "rejected": self.rejected, "last_rejection": self.last_rejection}
        status = DiagnosticStatus(
            level=self.level if level is None else level,
            name=f"athena_ros: {self._node.get_fully_qualified_name()}",
            message=self.message if message is None else message,
            hardware_id="athena_ros",
            values=[KeyValue(key=k, value=str(v)) for k, v in values.items()],
        )
        array = DiagnosticArray(status=[status])
        array.header.stamp = self._node.get_clock().now().to_msg()
        self._pub.publish(array)


def default_threads() -> int:
    """Torch threads for a training/scoring node: the cores it may use, one kept for the robot
    and recorder, the rest shared by curator and finetuner (1 on a 2-core machine)."""
    cores = len(os.sched_getaffinity(0))
    return max(1, (cores - 1) // 2)


def set_nice(node: Node, nice: int) -> None:
    """Give every thread of this process niceness ``nice`` (Linux niceness is per thread);
    below 0 needs CAP_SYS_NICE: then a warning, and the node runs on."""
    for tid in os.listdir("/proc/self/task"):
        try:
            os.setpriority(os.PRIO_PROCESS, int(tid), nice)
        except OSError as exc:
            node.get_logger().warning(f"cannot set nice {nice}: {exc}")
            return


def bound_work(node: Node) -> tuple[int, int]:
    """Declare and apply ``threads`` (torch intra-op threads; 0 = :func:`default_threads`) and
    ``nice`` (every thread of this process, default 10: below the recorder and the robot).
    Returns ``(threads, nice)``."""
    threads = int(node.declare_parameter("threads", 0).value) or default_threads()
    nice = int(node.declare_parameter("nice", 10).value)
    set_nice(node, nice)
    import torch

    torch.set_num_threads(threads)
    node.get_logger().info(f"{threads} torch thread(s), nice {nice}")
    return threads, nice


DDS_PROFILE_ENV = "FASTRTPS_DEFAULT_PROFILES_FILE"


def use_dds_profile() -> str | None:
    """Point Fast DDS at the shipped shared-memory profile (config/fastdds_shm.xml) unless a
    profile is already set, another RMW is chosen, or ``ATHENA_DDS_PROFILE=off``; returns it."""
    if os.environ.get(DDS_PROFILE_ENV) or os.environ.get("ATHENA_DDS_PROFILE") == "off":
        return os.environ.get(DDS_PROFILE_ENV)
    if os.environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp") != "rmw_fastrtps_cpp":
        return None
    path = shipped_dds_profile()
    if path is not None:
        os.environ[DDS_PROFILE_ENV] = path
    return path


def shipped_dds_profile(name: str = "fastdds_shm.xml") -> str | None:
    """The installed config/``name`` (a Fast DDS profile), None if it is not installed."""
    from ament_index_python.packages import PackageNotFoundError, get_package_share_directory

    try:
        share = get_package_share_directory("athena_ros")
    except (PackageNotFoundError, OSError):  # OSError: no AMENT_PREFIX_PATH
        share = os.path.join(sys.prefix, "share", "athena_ros")
    path = os.path.join(share, "config", name)
    return path if os.path.isfile(path) else None


def run(node_factory: Callable[[], Node], threads: int = 4) -> None:
    """Entry point of a node executable: init from ``sys.argv`` (``--ros-args`` included),
    spin (``threads`` > 1: a multi-threaded executor; 1: this thread, which created the node),
    shut down cleanly on SIGINT or SIGTERM. A node that refuses its parameters (ValueError,
    rclpy's ParameterException) exits with status 2 and one line on stderr, no traceback."""
    logging.basicConfig(level=logging.INFO, format="[%(levelname)s] [%(name)s]: %(message)s")
    use_dds_profile()
    rclpy.init(args=sys.argv)
    signal.signal(signal.SIGTERM, lambda *_: rclpy.try_shutdown())
    try:
        node = node_factory()
    except (ValueError, ParameterException) as exc:  # bad parameters: one line, no traceback
        print(f"{Path(sys.argv[0]).stem}: bad parameter: {exc}", file=sys.stderr)
        rclpy.try_shutdown()
        sys.exit(2)
    executor = (
        MultiThreadedExecutor(num_threads=threads) if threads > 1 else SingleThreadedExecutor()
    )
    executor.add_node(node)
    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        close = getattr(node, "close", None)
        if close is not None:
            close()
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
        rclpy.try_shutdown()

