"""Run athena_ros node executables as their own processes, found the way `ros2 run` finds them
(ament index -> <prefix>/lib/athena_ros/<name>), and talk to them from a client node."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from ament_index_python.packages import get_package_prefix
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node

from athena_ros.nodes.common import call_service, param_args


def executable(name: str) -> Path:
    """What `ros2 run athena_ros NAME` would execute."""
    return Path(get_package_prefix("athena_ros")) / "lib" / "athena_ros" / name


class NodeProcess:
    """One node executable with ``-p name:=value`` parameters, its output in ``log_path``."""

    def __init__(self, name: str, log_dir: Path, params: dict[str, Any] | None = None,
                 params_file: Path | None = None, cwd: Path | None = None) -> None:
        args = [str(executable(name)), "--ros-args"]
        if params_file is not None:
            args += ["--params-file", str(params_file)]
        args += param_args(params or {})
        self.name = name
        self.log_path = log_dir / f"{name}.log"
        self._log = open(self.log_path, "w")  # noqa: SIM115
        self.proc = subprocess.Popen(
            args, stdout=self._log, stderr=subprocess.STDOUT, cwd=cwd, env=dict(os.environ),
            start_new_session=True,
        )

    def alive(self) -> bool:
        return self.proc.poll() is None

    def output(self) -> str:
        self._log.flush()
        return self.log_path.read_text()

    def kill(self, sig: int = signal.SIGKILL) -> None:
        if self.alive():
            os.killpg(self.proc.pid, sig)
        self.proc.wait(timeout=20)

    def stop(self) -> None:
        if self.alive():
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.kill()
        self._log.close()


def call(node: Node, executor: SingleThreadedExecutor, srv_type, name: str, request,
         timeout: float = 20.0):
    """The response of service ``name`` through the product's :func:`call_service` (waits 60 s
    for the service to appear, then ``timeout`` s per attempt, retried with the request's id)."""
    client = node.create_client(srv_type, name)
    try:
        return call_service(client, request, timeout_s=timeout, wait_s=60.0,
                            spin=lambda s: executor.spin_once(timeout_sec=s),
                            logger=node.get_logger())
    finally:
        node.destroy_client(client)


def wait_for(executor: SingleThreadedExecutor, condition: Callable[[], bool], what: str,
             timeout: float = 60.0, procs: list[NodeProcess] = ()) -> None:
    """Spin until ``condition``; on timeout fail with the nodes' output."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return
        executor.spin_once(timeout_sec=0.05)
        for p in procs:
            assert p.alive(), f"{p.name} died:\n{p.output()[-4000:]}"
    logs = "\n".join(f"--- {p.name}\n{p.output()[-3000:]}" for p in procs)
    raise AssertionError(f"timed out waiting for {what}\n{logs}")


def first_curation_result(curator: NodeProcess, timeout: float = 300.0):
    """The first latched ``CurationResult`` on /athena/retained_demos; stops ``curator``."""
    import rclpy
    from athena_msgs.msg import CurationResult

    from athena_ros.nodes.common import LATCHED
    from tests.rosgraph import ros_context

    received: list[CurationResult] = []
    try:
        with ros_context() as context:
            node = rclpy.create_node("listener", context=context)
            node.create_subscription(CurationResult, "/athena/retained_demos", received.append,
                                     LATCHED)
            executor = SingleThreadedExecutor(context=context)
            executor.add_node(node)
            wait_for(executor, lambda: bool(received), "CurationResult", timeout, [curator])
            executor.shutdown()
    finally:
        curator.stop()
    return received[0]


def recorded_actions(bag: Path) -> np.ndarray:
    """Every ``/action`` message of an episode bag, in recording order (positions as sent),
    before the reader aligns the streams."""
    from mcap.reader import make_reader
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState

    from athena_ros.episodes.mcap_bag import mcap_path

    with open(mcap_path(bag), "rb") as f:
        rows = [list(deserialize_message(m.data, JointState).position)
                for _, c, m in make_reader(f).iter_messages() if c.topic == "/action"]
    return np.asarray(rows, dtype=np.float64).reshape(-1, 14)


def assert_every_action_recorded(bag: Path, expected: np.ndarray):
    """What the recorder and reader promise whatever the timing across processes, checked on
    the episode bag ``bag`` whose ``/action`` samples were ``expected``; returns the episode.

    Every sample is in the bag, in order. The reader matches the streams by reception time, so
    a sample whose joint state arrived (a few ms) after it, at the start, or before it, at the
    end, is cut: at most one at each end, and the reader says so in a warning.
    """
    from athena_ros.episodes.reader import read_episode

    np.testing.assert_array_equal(recorded_actions(bag), expected)
    episode = read_episode(bag)
    n, length = len(expected), episode.length
    starts = [k for k in (0, 1) if k + length <= n
              and np.array_equal(episode.actions, expected[k:k + length])]
    assert starts and n - length - starts[0] <= 1, (
        f"{bag.name}: the reader used {length} of the {n} recorded actions, not a window "
        f"missing at most one at each end")
    if length < n:
        assert any("trimmed" in w for w in episode.warnings), episode.warnings
    return episode
