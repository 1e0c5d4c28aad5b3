"""sim_robot on its own wall clock (``clock: realtime``) driven by policy_runner's chunked
actions produced off the control path: every action sent is recorded, states keep coming at
the robot's rate, and both nodes report their ticks (missed ticks, inference latency)."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.ros_required import require

require("rclpy")

import rclpy  # noqa: E402
from athena_msgs.msg import EpisodeEvent  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rosbags.highlevel import AnyReader  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

from athena_ros.episodes.reader import read_episode  # noqa: E402
from athena_ros.episodes.recording import lost_key  # noqa: E402
from athena_ros.episodes.writer import TYPESTORE  # noqa: E402
from athena_ros.nodes.common import events_qos  # noqa: E402
from tests.nodes_harness import NodeProcess, call, wait_for  # noqa: E402
from tests.rosgraph import ros_context  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.slow]
STEPS = 100  # 2 s at 50 Hz


def _checkpoint(path: Path) -> Path:
    from athena_ros.policy.checkpoint import save_checkpoint
    from athena_ros.policy.model import FlowMatchingPolicy
    from tests.policy_helpers import tiny_config  # tasks lift_left and lift_right

    model = FlowMatchingPolicy(tiny_config(horizon=8, execute=6))
    return save_checkpoint(path, model, {"episodes": []})  # untrained: timing, not skill


def _values(arrays: list, node: str) -> dict[str, str]:
    found: dict[str, str] = {}
    for array in arrays:
        for status in array.status:
            if status.name.endswith(node):
                found = {kv.key: kv.value for kv in status.values}
    return found


def test_realtime_rollout_is_recorded_and_reports_missed_ticks(tmp_path: Path) -> None:
    bags = tmp_path / "bags"
    ckpt = _checkpoint(tmp_path / "policy")
    procs = [
        NodeProcess("sim_robot", tmp_path, {"clock": "realtime"}),
        NodeProcess("recorder", tmp_path, {"bag_root": str(bags), "dataset": "rt",
                                           "min_free_mb": 1.0}),
        NodeProcess("policy_runner", tmp_path, {
            "clock": "realtime", "checkpoint": str(ckpt), "tasks": ["lift_right"],
            "rollouts_per_task": 1, "max_steps": STEPS}),
    ]
    try:
        with ros_context() as context:
            node = rclpy.create_node("rt_client", context=context)
            executor = SingleThreadedExecutor(context=context)
            executor.add_node(node)
            events, diags = [], []
            node.create_subscription(EpisodeEvent, "/athena/episodes", events.append,
                                     events_qos())
            node.create_subscription(DiagnosticArray, "/diagnostics", diags.append, 50)
            assert call(node, executor, Trigger, "/policy_runner/run_rollouts",
                        Trigger.Request()).success
            wait_for(executor, lambda: any(e.event == EpisodeEvent.EVENT_SAVED for e in events),
                     "a saved rollout", 120, procs)
            wait_for(executor, lambda: "missed_ticks" in _values(diags, "policy_runner"),
                     "policy_runner timing on /diagnostics", 30, procs)
            wait_for(executor, lambda: int(_values(diags, "sim_robot").get("ticks", 0)) > STEPS,
                     "sim_robot ticks", 30, procs)
            executor.shutdown()
    finally:
        for p in procs:
            p.stop()
    saved = next(e for e in events if e.event == EpisodeEvent.EVENT_SAVED)
    # Every action the policy sent is in the bag.
    with AnyReader([Path(saved.path)], default_typestore=TYPESTORE) as bag:
        assert sum(c.msgcount for c in bag.connections if c.topic == "/action") == STEPS
    ep = read_episode(saved.path)
    # The reader keeps the samples where every topic has data; the runner waits for the
    # robot's state after its last action before it stops the episode, so at most one action
    # at the start (before the robot's first state of the episode arrived) is trimmed.
    assert ep.kind == "rollout" and STEPS - 1 <= ep.length <= STEPS
    assert ep.custom_data[lost_key("/action")] == "0"
    runner, sim = _values(diags, "policy_runner"), _values(diags, "sim_robot")
    assert int(runner["ticks"]) == STEPS and 0 <= int(runner["missed_ticks"]) <= STEPS
    assert float(runner["inference_ms_mean"]) > 0
    assert int(sim["missed_ticks"]) >= 0 and sim["clock"] == "realtime"
    # The robot's clock ran on: states span the whole rollout at about 50 Hz.
    duration_s = (ep.timestamps_ns[-1] - ep.timestamps_ns[0]) / 1e9
    assert duration_s > 0.8 * (STEPS - 1) / 50
    print(f"realtime rollout: policy_runner {runner}; sim_robot ticks {sim['ticks']}, "
          f"missed {sim['missed_ticks']}")
