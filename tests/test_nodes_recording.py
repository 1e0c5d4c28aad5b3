"""sim_robot, recorder and labeler as separate processes on a localhost-only graph —
demos recorded through the real topic path, labels, bad input, and a SIGKILL mid-episode."""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path

import pytest

from tests.ros_required import require

require("rclpy")

import rclpy  # noqa: E402
from athena_msgs.msg import EpisodeEvent, RolloutLabel, SimStatus  # noqa: E402
from athena_msgs.srv import DiscardEpisode, ResetSim, StartEpisode, StopEpisode  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from athena_ros.episodes import facts as F  # noqa: E402
from athena_ros.episodes.labels import read_metadata  # noqa: E402
from athena_ros.episodes.reader import list_episodes, read_episode  # noqa: E402
from athena_ros.episodes.recording import KEY_INCOMPLETE  # noqa: E402
from athena_ros.nodes.common import CONTROL, action_msg, events_qos  # noqa: E402
from athena_ros.sim import run_expert  # noqa: E402
from tests.nodes_harness import (  # noqa: E402
    NodeProcess,
    assert_every_action_recorded,
    call,
    wait_for,
)
from tests.rosgraph import ros_context  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.slow]
DATASET = "graph_test"
PUBLISHED = ("/action", "/follower_left/joint_states", "/follower_right/joint_states")


@pytest.fixture
def graph(tmp_path: Path):
    """sim_robot, recorder and labeler processes plus a client node in this process."""
    bags = tmp_path / "bags"
    common = {"bag_root": str(bags), "dataset": DATASET}
    procs = {
        "sim_robot": NodeProcess("sim_robot", tmp_path, {"real_time_factor": 4.0}),
        "recorder": NodeProcess("recorder", tmp_path, common),
        "labeler": NodeProcess("labeler", tmp_path, common),
    }
    with ros_context() as context:
        node = rclpy.create_node("test_client", context=context)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        state = {"status": None, "events": [], "diagnostics": [],
                 "published": {topic: [] for topic in PUBLISHED}, "published_in": {}}
        node.create_subscription(SimStatus, "/sim/status", lambda m: state.update(status=m), 50)
        node.create_subscription(
            EpisodeEvent, "/athena/episodes", state["events"].append, events_qos()
        )
        node.create_subscription(DiagnosticArray, "/diagnostics", state["diagnostics"].append, 50)
        for topic in PUBLISHED:
            node.create_subscription(JointState, topic, state["published"][topic].append, CONTROL)
        try:
            yield node, executor, procs, state, bags
        finally:
            executor.shutdown()
            for p in procs.values():
                p.stop()


def record(node, executor, procs, state, task: str, kind: str, seed: int) -> tuple[str, int]:
    """Record one scripted-teleop episode through the topics; return (episode_id, length)."""
    started = call(node, executor, StartEpisode, "/recorder/start_episode",
                   StartEpisode.Request(task=task, kind=kind))
    assert started.success, started.message
    state["status"] = None
    # The sim's publishers have matched the recorder's subscriptions (under load the first
    # teleop could otherwise run before, and its messages reach nobody): the sim reports
    # /action matched by itself, the recorder and this client, joint states by two.
    wanted = {"/action": 3, **{topic: 2 for topic in PUBLISHED[1:]}}
    wait_for(executor, lambda: all(
        int(sim_values(state).get(f"subscribers {t}", 0)) >= n for t, n in wanted.items()),
        "the sim's publishers matched by the recorder", 60, list(procs.values()))
    for messages in state["published"].values():  # from here on: what this episode publishes
        messages.clear()
    reset = call(node, executor, ResetSim, "/sim_robot/reset",
                 ResetSim.Request(task=task, seed=seed, teleop=True, defect="clean"))
    assert reset.success and reset.steps > 0, reset.message

    def done() -> bool:
        s = state["status"]
        return (s is not None and (s.task, s.seed, s.step) == (task, seed, reset.steps)
                and not s.teleop_active)

    wait_for(executor, done, f"teleop of {task}", 120, list(procs.values()))
    stopped = call(node, executor, StopEpisode, "/recorder/stop_episode",
                   StopEpisode.Request(episode_id=started.episode_id))
    assert stopped.success, stopped.message
    state["published_in"][started.episode_id] = {k: list(v) for k, v in state["published"].items()}
    return started.episode_id, reset.steps


def sim_values(state) -> dict[str, str]:
    """The latest /diagnostics values of sim_robot."""
    for array in reversed(state["diagnostics"]):
        for status in array.status:
            if status.name.endswith("/sim_robot") and not status.message.startswith("rejected"):
                return {kv.key: kv.value for kv in status.values}
    return {}


def file_hashes(root: Path) -> dict[str, str]:
    """SHA-256 of every file under ``root`` (directories by their presence), by relative path."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            if p.is_file() else "dir" for p in sorted(root.rglob("*"))}


def rejections(state) -> list[str]:
    statuses = [s for array in state["diagnostics"] for s in array.status]
    return [s.message for s in statuses if s.message.startswith("rejected")]


def test_demo_and_rollout_recorded_and_labeled(graph) -> None:
    node, executor, procs, state, bags = graph
    demo_id, steps = record(node, executor, procs, state, "lift_right", "demo", seed=3)
    rollout_id, _ = record(node, executor, procs, state, "lift_right", "rollout", seed=4)

    # The teleop publishes the scripted expert's actions; the follower's states are the
    # simulator's answers to them: the bag holds exactly those arrays, every action of them.
    expert = run_expert("lift_right", 3, "clean")
    assert len(expert.actions) == steps
    sent = state["published_in"][demo_id]
    assert [list(m.position) for m in sent["/action"]] == expert.actions.tolist()
    demo = assert_every_action_recorded(bags / DATASET / demo_id, expert.actions)
    assert demo.kind == "demo" and demo.task == "lift_right"
    for topic, half in zip(PUBLISHED[1:], (slice(0, 7), slice(7, 14)), strict=True):
        published = [list(m.position) for m in sent[topic]]
        rows = demo.qpos[:, half].tolist()
        missing = [t for t, row in enumerate(rows) if row not in published]
        assert not missing, f"{topic}: states {missing[:5]} of the bag were never published"
        order = [published.index(row) for row in rows]
        assert order == sorted(order), f"{topic}: recorded out of order"
    saved = [e.episode_id for e in state["events"] if e.event == EpisodeEvent.EVENT_SAVED]
    assert saved == [demo_id, rollout_id]

    labels = node.create_publisher(RolloutLabel, "/athena/rollout_labels", 10)
    wait_for(executor, lambda: labels.get_subscription_count() > 0, "labeler subscription")
    labels.publish(RolloutLabel(episode_id=rollout_id, success=True, source="auto"))
    labels.publish(RolloutLabel(episode_id=rollout_id, success=False, source="operator",
                                note="dropped the cube"))
    labels.publish(RolloutLabel(episode_id=rollout_id, success=True, source="auto"))

    def history() -> list:
        custom = read_metadata(bags / DATASET / rollout_id).get("custom_data") or {}
        return json.loads(custom.get(F.KEY_LABEL_HISTORY, "[]"))

    wait_for(executor, lambda: len(history()) == 3, "three labels", 30, list(procs.values()))
    rollout = read_episode(bags / DATASET / rollout_id)
    assert rollout.label == "failure"  # the operator's label overrides the automatic ones
    assert [h["source"] for h in history()] == ["auto", "operator", "auto"]
    wait_for(executor, lambda: sum(e.event == EpisodeEvent.EVENT_LABELED
                                   for e in state["events"]) == 3, "three labeled events")

    # Labels live in the bag: a restarted labeler and a fresh read still see them.
    procs["labeler"].stop()
    assert read_episode(bags / DATASET / rollout_id).label == "failure"


def test_bad_input_is_rejected_and_nodes_keep_running(graph) -> None:
    node, executor, procs, state, bags = graph
    demo_id, _ = record(node, executor, procs, state, "lift_left", "demo", seed=1)
    before = file_hashes(bags)

    labels = node.create_publisher(RolloutLabel, "/athena/rollout_labels", 10)
    wait_for(executor, lambda: labels.get_subscription_count() > 0, "labeler subscription")
    for episode_id in ("no_such_episode", demo_id, "../x", "../../etc/passwd"):
        labels.publish(RolloutLabel(episode_id=episode_id, success=True, source="operator"))
    labels.publish(RolloutLabel(episode_id=demo_id, success=True, source="someone"))
    actions = node.create_publisher(JointState, "/action", CONTROL)
    wait_for(executor, lambda: actions.get_subscription_count() > 0, "sim /action subscription")
    actions.publish(JointState(position=[0.0] * 13))
    actions.publish(JointState(name=["left_waist"] * 14, position=[0.0] * 14))
    bad_kind = call(node, executor, StartEpisode, "/recorder/start_episode",
                    StartEpisode.Request(task="lift_left", kind="movie"))
    bad_task = call(node, executor, StartEpisode, "/recorder/start_episode",
                    StartEpisode.Request(task="../escape", kind="demo"))
    assert not bad_kind.success and "kind" in bad_kind.message
    assert not bad_task.success and "task" in bad_task.message
    bad_reset = call(node, executor, ResetSim, "/sim_robot/reset", ResetSim.Request(task="fly"))
    assert not bad_reset.success

    wait_for(executor, lambda: len(rejections(state)) >= 10, "ten rejections", 30,
             list(procs.values()))
    reasons = "\n".join(rejections(state))
    for expected in ("unknown episode", "only rollouts", "invalid episode id", "source",
                     "14 positions", "14 ALOHA joints", "unknown task"):
        assert expected in reasons, f"no rejection mentions {expected!r}:\n{reasons}"
    assert all(p.alive() for p in procs.values())
    # Still working after all that, and nothing was written anywhere.
    after = file_hashes(bags)
    changed = sorted(k for k in before.keys() | after.keys() if before.get(k) != after.get(k))
    assert not changed, f"written although every input was rejected: {changed}"
    record(node, executor, procs, state, "lift_left", "demo", seed=2)


def test_discarded_episode_leaves_nothing(graph) -> None:
    node, executor, procs, state, bags = graph
    started = call(node, executor, StartEpisode, "/recorder/start_episode",
                   StartEpisode.Request(task="lift_right", kind="demo"))
    call(node, executor, ResetSim, "/sim_robot/reset",
         ResetSim.Request(task="lift_right", seed=9, teleop=True))
    wait_for(executor, lambda: state["status"] is not None and state["status"].seed == 9
             and state["status"].step >= 20, "20 teleop steps", 60, list(procs.values()))
    discarded = call(node, executor, DiscardEpisode, "/recorder/discard_episode",
                     DiscardEpisode.Request(episode_id=started.episode_id))
    assert discarded.success, discarded.message
    assert not (bags / DATASET / started.episode_id).exists()
    wait_for(executor, lambda: any(e.event == EpisodeEvent.EVENT_DISCARDED
                                   and e.episode_id == started.episode_id
                                   for e in state["events"]), "discarded event")
    again = call(node, executor, StopEpisode, "/recorder/stop_episode", StopEpisode.Request())
    assert not again.success and "no episode is recording" in again.message


def recorder_samples(state, episode_id: str) -> int:
    """The latest ``samples`` (actions written) the recorder's diagnostics report for it."""
    latest = -1
    for array in state["diagnostics"]:
        for status in array.status:
            values = {kv.key: kv.value for kv in status.values}
            if values.get("recording") == episode_id and "samples" in values:
                latest = int(values["samples"])
    return latest


def test_sigkill_after_n_written_steps_recovers_them(graph, tmp_path: Path) -> None:
    """Behaviour, whatever the crash-safety mechanism (journal, MCAP chunks): SIGKILL once the
    recorder reports N actions written and its flush period has passed; the restarted recorder
    recovers a bag of the interrupted episode with those N steps, actions equal to the
    expert's, marked incomplete; saved episodes stay byte for byte as they were."""
    node, executor, procs, state, bags = graph
    saved_id, _ = record(node, executor, procs, state, "lift_right", "demo", seed=5)
    saved_before = file_hashes(bags / DATASET / saved_id)
    saved_length = read_episode(bags / DATASET / saved_id).length
    started = call(node, executor, StartEpisode, "/recorder/start_episode",
                   StartEpisode.Request(task="lift_right", kind="demo"))
    assert started.success, started.message
    state["status"] = None
    reset = call(node, executor, ResetSim, "/sim_robot/reset",
                 ResetSim.Request(task="lift_right", seed=6, teleop=False))
    assert reset.success, reset.message
    # Drive the robot ourselves, one expert action per applied step, so that exactly N
    # actions exist when the recorder dies.
    expert = run_expert("lift_right", 6, "clean")
    n = 40
    actions = node.create_publisher(JointState, "/action", CONTROL)
    wait_for(executor, lambda: actions.get_subscription_count() >= 2, "/action subscribers")
    for k in range(n):
        actions.publish(action_msg(expert.actions[k], round(k * 1e9 / 50)))
        wait_for(executor, lambda k=k: state["status"] is not None
                 and state["status"].step == k + 1, f"sim step {k + 1}", 30,
                 list(procs.values()))
    wait_for(executor, lambda: recorder_samples(state, started.episode_id) == n,
             f"recorder reporting {n} actions written", 30, list(procs.values()))
    settle = time.monotonic() + 1.0  # > the recorder's flush_s: what a crash may lose
    wait_for(executor, lambda: time.monotonic() > settle, "the recorder's flush period")
    procs["recorder"].kill()  # SIGKILL: no handler runs, no clean close of the bag

    interrupted = bags / DATASET / started.episode_id
    assert not (interrupted / "metadata.yaml").exists()
    procs["recorder"].stop()
    procs["recorder"] = NodeProcess("recorder", tmp_path, {"bag_root": str(bags),
                                                           "dataset": DATASET})
    lost = bags / DATASET / ".incomplete" / started.episode_id
    wait_for(executor, lambda: (interrupted / "metadata.yaml").exists() or lost.exists(),
             "recovery on restart", 60, list(procs.values()))
    assert not lost.exists(), "the interrupted episode was not recovered"
    # the N published actions, nothing after them
    recovered = assert_every_action_recorded(interrupted, expert.actions[:n])
    assert recovered.custom_data[KEY_INCOMPLETE] == "true"
    assert recovered.kind == "demo" and recovered.task == "lift_right"
    infos = {i.episode_id: i for i in list_episodes(bags / DATASET)}
    assert infos[saved_id].ok and infos[started.episode_id].ok
    assert read_episode(bags / DATASET / saved_id).length == saved_length
    assert file_hashes(bags / DATASET / saved_id) == saved_before


def test_sim_robot_publishes_camera_images(tmp_path: Path) -> None:
    from sensor_msgs.msg import Image

    sim = NodeProcess("sim_robot", tmp_path, {"publish_images": True})
    images: dict[str, Image] = {}
    try:
        with ros_context() as context:
            node = rclpy.create_node("viewer", context=context)
            executor = SingleThreadedExecutor(context=context)
            executor.add_node(node)
            for cam in ("cam_high", "cam_left_wrist", "cam_right_wrist"):
                node.create_subscription(Image, f"/{cam}/camera/color/image_rect_raw",
                                         lambda m, c=cam: images.setdefault(c, m), 5)
            reset = call(node, executor, ResetSim, "/sim_robot/reset",
                         ResetSim.Request(task="lift_right", seed=1))
            assert reset.success
            wait_for(executor, lambda: len(images) == 3, "three camera images", 60, [sim])
            executor.shutdown()
    finally:
        sim.stop()
    for image in images.values():
        assert (image.height, image.width, image.encoding) == (240, 320, "rgb8")
        assert len(image.data) == 240 * 320 * 3 and len(set(bytes(image.data))) > 16
