"""Labels: `athena-ros label` reports the labeler's verdict; containment inside the
dataset; labels for a stale recording wait in a journal that survives a restart and are written
after recovery; bad node parameters give one line, not a traceback; a missing bag_root warns."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.ros_required import require

require("rclpy")

import rclpy  # noqa: E402
from athena_msgs.msg import EpisodeEvent, RolloutLabel  # noqa: E402
from athena_msgs.srv import DiscardEpisode, StartEpisode  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from athena_ros.episodes import facts as F  # noqa: E402
from athena_ros.episodes.errors import EpisodeError  # noqa: E402
from athena_ros.episodes.labels import read_metadata  # noqa: E402
from athena_ros.episodes.pending import JOURNAL_NAME  # noqa: E402
from athena_ros.episodes.recording import KEY_INCOMPLETE, MARKER  # noqa: E402
from athena_ros.episodes.topics import JOINT_NAMES  # noqa: E402
from athena_ros.episodes.writer import write_episode  # noqa: E402
from athena_ros.nodes.common import CONTROL, action_msg, events_qos  # noqa: E402
from tests.nodes_harness import NodeProcess, call, wait_for  # noqa: E402
from tests.rosgraph import ros_context  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.slow]
REPO = Path(__file__).resolve().parents[1]
DATASET = "lab"


def label_cli(*args: str, timeout: float = 60.0) -> tuple[int, str]:
    """``athena-ros label ARGS``: (exit status, output)."""
    code = "import sys; from athena_ros.cli import main; sys.exit(main(sys.argv[1:]))"
    done = subprocess.run([sys.executable, "-c", code, "label", *args, "--timeout", "60"],
                          capture_output=True, text=True, cwd=REPO, timeout=timeout + 60)
    return done.returncode, done.stdout + done.stderr


def _rollout(bags: Path, dataset: str, eid: str, kind: str = "rollout") -> Path:
    rng = np.random.default_rng(0)
    return write_episode(bags, dataset, eid, kind=kind, task="lift_right",
                         qpos=rng.normal(size=(6, 14)), actions=rng.normal(size=(5, 14)))


def _custom(path: Path) -> dict:
    return read_metadata(path).get("custom_data") or {}


@pytest.fixture
def client():
    """A client node on the test graph that collects /diagnostics and /athena/episodes."""
    with ros_context() as context:
        node = rclpy.create_node("label_test_client", context=context)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        state = {"diagnostics": [], "events": []}
        node.create_subscription(DiagnosticArray, "/diagnostics",
                                 lambda a: state["diagnostics"].extend(a.status), 100)
        node.create_subscription(EpisodeEvent, "/athena/episodes", state["events"].append,
                                 events_qos())
        try:
            yield node, executor, state
        finally:
            executor.shutdown()


def labeler_statuses(state) -> list[DiagnosticStatus]:
    return [s for s in state["diagnostics"] if s.name.endswith("/labeler")]


def labeler_rejected(state, text: str) -> bool:
    """A labeler status reports a rejection containing ``text``: the one published at the
    rejection, or ``last_rejection`` of every later one (the first can go out before this
    test's /diagnostics subscription has matched a freshly started labeler)."""
    return any(text in s.message or any(kv.key == "last_rejection" and text in kv.value
                                        for kv in s.values)
               for s in labeler_statuses(state))


def test_label_cli_exit_status_is_the_labelers_verdict(tmp_path: Path, client) -> None:
    node, executor, state = client
    bags = tmp_path / "bags"
    good = _rollout(bags, DATASET, "rollout-good")
    _rollout(bags, DATASET, "demo-1", kind="demo")
    broken = _rollout(bags, DATASET, "rollout-broken")
    (broken / "metadata.yaml").write_text("rosbag2_bagfile_information: [unterminated\n")
    other = _rollout(bags, "other", "rollout-theirs")
    (bags / DATASET / "rollout-link").symlink_to(Path("..") / "other" / "rollout-theirs")
    theirs = (other / "metadata.yaml").read_bytes()
    labeler = NodeProcess("labeler", tmp_path, {"bag_root": str(bags), "dataset": DATASET})
    try:
        rc, out = label_cli("rollout-good", "--failure", "--note", "dropped it")
        assert rc == 0 and "written" in out, out
        custom = _custom(good)
        assert (custom[F.KEY_LABEL], custom[F.KEY_LABEL_SOURCE]) == ("failure", "operator")
        assert json.loads(custom[F.KEY_LABEL_HISTORY])[-1]["note"] == "dropped it"

        for episode_id, extra, expected in (
            ("does-not-exist", (), "unknown episode"),
            ("demo-1", (), "only rollouts"),
            ("rollout-broken", (), "unreadable bag metadata"),
            ("rollout-link", (), "outside its dataset"),
            ("rollout-good", ("--dataset", "other"), "labels dataset 'lab'"),
        ):
            rc, out = label_cli(episode_id, "--success", *extra)
            assert rc == 1 and "rejected" in out and expected in out, (episode_id, rc, out)
        rc, out = label_cli("../escape", "--success")
        assert rc == 2 and "invalid episode id" in out, out

        # The topic path (ros2 topic pub) is checked alike; its verdict goes to /diagnostics.
        labels = node.create_publisher(RolloutLabel, "/athena/rollout_labels", 10)
        wait_for(executor, lambda: labels.get_subscription_count() > 0, "labeler subscription",
                 30, [labeler])
        labels.publish(RolloutLabel(episode_id="rollout-link", success=True, source="operator"))
        wait_for(executor, lambda: labeler_rejected(state, "outside"),
                 "rejection of the symlinked episode on /diagnostics", 30, [labeler])
        assert labeler.alive()
    finally:
        labeler.stop()
    assert (other / "metadata.yaml").read_bytes() == theirs  # the other dataset is untouched
    assert _custom(good)[F.KEY_LABEL] == "failure"
    log = labeler.log_path.read_text()
    assert "written" in log and "rejected" in log


def test_label_cli_without_a_labeler_says_so(tmp_path: Path) -> None:
    code = "import sys; from athena_ros.cli import main; sys.exit(main(sys.argv[1:]))"
    done = subprocess.run(
        [sys.executable, "-c", code, "label", "rollout-1", "--success", "--service",
         "/nobody/label", "--timeout", "2"], capture_output=True, text=True, cwd=REPO, timeout=60)
    assert done.returncode == 4, done.stdout + done.stderr
    assert "no labeler answered" in done.stdout and "Nothing was labeled" in done.stdout


def test_label_for_a_stale_recording_survives_restart_and_lands_after_recovery(
    tmp_path: Path, client
) -> None:
    node, executor, state = client
    bags = tmp_path / "bags"
    common = {"bag_root": str(bags), "dataset": DATASET}
    labeler_params = {**common, "stale_after_s": 2.0}
    procs = {"recorder": NodeProcess("recorder", tmp_path, common),
             "labeler": NodeProcess("labeler", tmp_path, labeler_params)}
    try:
        # A pending label for an episode that is then discarded is rejected with the reason.
        discarded = call(node, executor, StartEpisode, "/recorder/start_episode",
                         StartEpisode.Request(task="lift_right", kind="rollout"))
        rc, out = label_cli(discarded.episode_id, "--success")
        assert rc == 3 and "still recording" in out, out
        assert call(node, executor, DiscardEpisode, "/recorder/discard_episode",
                    DiscardEpisode.Request(episode_id=discarded.episode_id)).success
        wait_for(executor, lambda: labeler_rejected(state, "discarded"),
                 "rejection of the label of a discarded episode", 30, list(procs.values()))
        assert not (bags / DATASET / JOURNAL_NAME).exists()

        started = call(node, executor, StartEpisode, "/recorder/start_episode",
                       StartEpisode.Request(task="lift_right", kind="rollout"))
        assert started.success, started.message
        episode = bags / DATASET / started.episode_id
        actions = node.create_publisher(JointState, "/action", CONTROL)
        wait_for(executor, lambda: actions.get_subscription_count() > 0, "recorder /action")
        sent = []

        def recorded_30() -> bool:
            """Publish actions until the recorder reports 30 written (the first ones may go
            out before its subscription has matched this publisher)."""
            samples = [int(dict((kv.key, kv.value) for kv in s.values).get("samples", 0))
                       for s in state["diagnostics"]
                       if any(kv.key == "recording" and kv.value == started.episode_id
                              for kv in s.values)]
            if max(samples, default=0) >= 30:
                return True
            actions.publish(action_msg(np.full(len(JOINT_NAMES), 0.01 * len(sent)),
                                       1_000_000 * (len(sent) + 1)))
            sent.append(1)
            return False

        wait_for(executor, recorded_30, "30 recorded actions", 60, list(procs.values()))
        time.sleep(1.0)  # the recorder ends an MCAP chunk every 0.2 s: on disk by now
        assert (episode / MARKER).exists()

        rc, out = label_cli(started.episode_id, "--failure", "--note", "live")
        assert rc == 3 and "still recording" in out, out

        procs["recorder"].kill()  # SIGKILL: its .recording marker is now stale
        wait_for(executor, lambda: any("recorder gone" in s.message
                                       for s in labeler_statuses(state)),
                 "the labeler noticing the recorder is gone", 30, [procs["labeler"]])
        rc, out = label_cli(started.episode_id, "--success", "--note", "stale")
        assert rc == 3 and "stale" in out and "recorder" in out, out
        journal = bags / DATASET / JOURNAL_NAME
        assert [e["note"] for e in json.loads(journal.read_text())] == ["live", "stale"]

        procs["labeler"].stop()  # the pending labels live in the journal, not in memory
        procs["labeler"] = NodeProcess("labeler", tmp_path, labeler_params)
        wait_for(executor, lambda: "replayed 2 pending label(s)" in procs["labeler"].output(),
                 "journal replayed", 60, [procs["labeler"]])
        assert not (episode / "metadata.yaml").exists()

        procs["recorder"].stop()
        procs["recorder"] = NodeProcess("recorder", tmp_path, common)  # recovers the episode

        def history() -> list[dict]:
            try:
                return json.loads(_custom(episode).get(F.KEY_LABEL_HISTORY, "[]"))
            except EpisodeError:  # not recovered yet
                return []

        wait_for(executor, lambda: len(history()) == 2 and not journal.exists(),
                 "pending labels written", 60, list(procs.values()))
        custom = _custom(episode)
        assert custom[KEY_INCOMPLETE] == "true"  # recovered from the crash journal
        assert [h["note"] for h in json.loads(custom[F.KEY_LABEL_HISTORY])] == ["live", "stale"]
        assert custom[F.KEY_LABEL] == "success"  # the later operator label stands
        wait_for(executor, lambda: sum(e.event == EpisodeEvent.EVENT_LABELED
                                       and e.episode_id == started.episode_id
                                       for e in state["events"]) == 2, "two labeled events")

    finally:
        for p in procs.values():
            p.stop()


@pytest.mark.parametrize(("name", "params", "expected"), [
    ("labeler", {"dataset": "bad name"}, "invalid dataset 'bad name'"),
    ("labeler", {"stale_after_s": "soon"}, "stale_after_s"),
    ("recorder", {"dataset": "../up"}, "invalid dataset '../up'"),
], ids=["labeler-bad-dataset", "labeler-wrong-type", "recorder-bad-dataset"])
def test_bad_parameters_give_one_line_not_a_traceback(tmp_path: Path, name: str, params: dict,
                                                       expected: str) -> None:
    proc = NodeProcess(name, tmp_path, {"bag_root": str(tmp_path / "bags"), **params})
    try:
        proc.proc.wait(timeout=60)
    finally:
        proc.stop()
    out = proc.log_path.read_text()
    assert proc.proc.returncode == 2, out
    assert "Traceback" not in out and expected in out, out
    lines = [line for line in out.splitlines() if "bad parameter" in line]
    assert len(lines) == 1 and expected in lines[0], out


def test_missing_bag_root_is_a_warning_on_diagnostics(tmp_path: Path, client) -> None:
    node, executor, state = client
    labeler = NodeProcess("labeler", tmp_path, {"bag_root": str(tmp_path / "nowhere")})
    try:
        wait_for(executor, lambda: any(
            s.level == DiagnosticStatus.WARN and "does not exist" in s.message
            for s in labeler_statuses(state)), "bag_root warning on /diagnostics", 60, [labeler])
        assert "does not exist" in labeler.output()
        (tmp_path / "nowhere").mkdir()  # once it exists, the warning clears
        since = len(labeler_statuses(state))
        wait_for(executor, lambda: any(s.message == "ok"
                                       for s in labeler_statuses(state)[since:]),
                 "warning cleared", 30, [labeler])
    finally:
        labeler.stop()
