"""What every athena_ros node shares: QoS presets, diagnostics, message conversion, main()."""

from __future__ import annotations

import importlib
import logging
import os
import signal
import sys
import threading
import time
import uuid
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.client import Client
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
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import JointState

from athena_ros import progress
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
    ``nice`` (every thread of this process, default 10: below the recorder and the robot; and
    this session's autogroup when the process is alone in it,
    :func:`~athena_ros.nodes.autogroup.lower_session_priority`).
    Returns ``(threads, nice)``."""
    threads = int(node.declare_parameter("threads", 0).value) or default_threads()
    nice = int(node.declare_parameter("nice", 10).value)
    set_nice(node, nice)
    from athena_ros.nodes.autogroup import lower_session_priority

    session = lower_session_priority(nice)  # niceness alone ranks only within a session
    import torch

    torch.set_num_threads(threads)
    node.get_logger().info(f"{threads} torch thread(s), nice {nice} ({session})")
    return threads, nice


class ServiceCallError(RuntimeError):
    """A service that did not appear, or did not answer, within its deadline (named)."""


def new_request_id() -> str:
    """A fresh client-chosen request id: its retries are answered once (:class:`ReplyCache`)."""
    return uuid.uuid4().hex


def _until(condition: Callable[[], bool], seconds: float,
           spin: Callable[[float], None] | None) -> bool:
    """Whether ``condition`` came true within ``seconds``; ``spin(s)`` advances the caller's
    executor for at most ``s`` (None: another thread spins the node, so just poll)."""
    deadline = time.monotonic() + seconds
    while not condition():
        left = deadline - time.monotonic()
        if left <= 0:
            return False
        if spin is None:
            time.sleep(min(0.01, left))
        else:
            spin(min(0.05, left))
    return True


def call_service(client: Client, request: Any, *, timeout_s: float = 10.0, attempts: int = 3,
                 wait_s: float | None = None, spin: Callable[[float], None] | None = None,
                 logger: Any = None) -> Any:
    """The response of ``client``'s service to ``request``, or :class:`ServiceCallError`.

    Waits at most ``wait_s`` (default ``timeout_s``) for the service to appear, then sends the
    request and waits ``timeout_s`` for its answer, at most ``attempts`` times. A retry is what
    recovers a lost reply: a freshly started server may answer before its reply writer has
    matched this client's reply reader, and Fast DDS then drops the reply. Retries are safe
    because every request is idempotent: a request with an empty ``request_id`` field gets a
    fresh id here (the same for all its attempts), and servers answer a repeated id with their
    first answer (:class:`ReplyCache`); requests without the field must be idempotent as they
    are (a stop names its episode). ``spin(seconds)`` advances the caller's executor; None when
    another thread spins the client's node.
    """
    name = client.srv_name
    if getattr(request, "request_id", None) == "":
        request.request_id = new_request_id()
    wait_s = timeout_s if wait_s is None else wait_s
    if not _until(client.service_is_ready, wait_s, spin):
        raise ServiceCallError(
            f"service {name} did not appear within {wait_s:g} s: is its node running, on this "
            "ROS_DOMAIN_ID?")
    for attempt in range(1, attempts + 1):
        future = client.call_async(request)
        if _until(future.done, timeout_s, spin):
            return future.result()
        client.remove_pending_request(future)  # a late reply to it is then ignored
        future.cancel()
        if logger is not None and attempt < attempts:
            logger.warning(f"service {name}: no answer within {timeout_s:g} s (attempt "
                           f"{attempt} of {attempts}); asking again")
    raise ServiceCallError(
        f"service {name} did not answer: {attempts} attempt(s) of {timeout_s:g} s each "
        f"({wait_s + attempts * timeout_s:g} s in all, with the wait for it to appear)")


class ReplyCache:
    """The answers to the last ``size`` requests by key (a request id, or the episode a stop
    names), so that a retried request whose reply was lost is answered again, not run twice."""

    def __init__(self, key: Callable[[Any], str], size: int = 256, logger: Any = None) -> None:
        self._key, self._size, self._logger = key, size, logger
        self._answers: OrderedDict[str, Any] = OrderedDict()
        self._lock = threading.Lock()  # a retry arriving during the first call waits for it

    def wrap(self, callback: Callable[[Any, Any], Any]) -> Callable[[Any, Any], Any]:
        """``callback(request, response)`` answering repeated keys from the cache; an empty
        key is always served afresh."""
        def serve(request: Any, response: Any) -> Any:
            key = self._key(request)
            if not key:
                return callback(request, response)
            with self._lock:
                if key in self._answers:
                    if self._logger is not None:
                        self._logger.info(f"repeated request {key}: answered as before")
                    return self._answers[key]
                answer = callback(request, response)
                self._answers[key] = answer
                while len(self._answers) > self._size:
                    self._answers.popitem(last=False)
                return answer

        return serve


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


class NodeLogHandler(logging.Handler):
    """Sends the core's ``logging`` records (reading, featurizing, curating) to a node's
    logger, so they reach ``/rosout`` and the ROS log files with the node's name."""

    def __init__(self, node: Node) -> None:
        super().__init__()
        self._logger = node.get_logger()

    def emit(self, record: logging.LogRecord) -> None:
        try:
            text = f"{record.name}: {record.getMessage()}"
            if record.levelno >= logging.ERROR:
                self._logger.error(text)
            elif record.levelno >= logging.WARNING:
                self._logger.warning(text)
            elif record.levelno >= logging.INFO:
                self._logger.info(text)
            else:
                self._logger.debug(text)
        except Exception:  # a log line never takes a node down
            self.handleError(record)


def run(node_factory: Callable[[], Node], threads: int = 4) -> None:
    """Entry point of a node executable: init from ``sys.argv`` (``--ros-args`` included),
    spin (``threads`` > 1: a multi-threaded executor; 1: this thread, which created the node),
    shut down cleanly on SIGINT or SIGTERM. A node that refuses its parameters (ValueError,
    rclpy's ParameterException) exits with status 2 and one line on stderr, no traceback.
    SIGTERM (``kill``, systemd, the loop's parent-death signal) only records the request, seen
    by the main thread within 0.25 s: a shutdown inside the handler could wait forever on a
    lock the interrupted main thread held."""
    logging.basicConfig(level=logging.INFO, format="[%(levelname)s] [%(name)s]: %(message)s")
    progress.enable(False)  # a node reports through its logger, not bars on stderr
    use_dds_profile()
    stop: list[int] = []
    rclpy.init(args=sys.argv, signal_handler_options=SignalHandlerOptions.SIGINT)
    signal.signal(signal.SIGTERM, lambda signum, _frame: stop.append(signum))
    try:
        node = node_factory()
    except (ValueError, ParameterException) as exc:  # bad parameters: one line, no traceback
        print(f"{Path(sys.argv[0]).stem}: bad parameter: {exc}", file=sys.stderr)
        rclpy.try_shutdown()
        sys.exit(2)
    core = logging.getLogger("athena_ros")
    core.addHandler(NodeLogHandler(node))
    core.propagate = False  # once, through the node's logger
    executor = (
        MultiThreadedExecutor(num_threads=threads) if threads > 1 else SingleThreadedExecutor()
    )
    executor.add_node(node)
    try:
        while not stop and rclpy.ok():
            executor.spin_once(timeout_sec=0.25)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        if rclpy.ok():  # else a shutdown beside the spin (SIGINT's) invalidated its wait set
            raise
    finally:
        close = getattr(node, "close", None)
        if close is not None:
            close()
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
        rclpy.try_shutdown()
