"""Datasets of good episode bags plus one bad entry: the bad input the reader must survive.

Every builder writes real MCAP bags with the project's writer (or rosbags' own, for the
Interbotix layout) and then damages one entry the way a new user's data was found damaged.
``CASES`` maps a case name to ``(builder, reason)``: the builder adds the bad entry to a
dataset directory, ``reason`` is a regex the skip reason (or the refusal) must match.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from pathlib import Path

import numpy as np
import yaml

from athena_ros.episodes import EpisodeWriter, write_episode
from athena_ros.episodes import facts as F
from athena_ros.episodes.topics import (
    ACTION,
    JOINT_NAMES,
    JOINT_STATE_TYPE,
    LEFT_JOINT_NAMES,
    LEFT_JOINT_STATES,
    OBJECT_POSE,
    POSE_STAMPED_TYPE,
    RIGHT_JOINT_NAMES,
    RIGHT_JOINT_STATES,
)
from athena_ros.episodes.writer import joint_state_cdr, pose_stamped_cdr

TASKS = ("lift_left", "lift_right")
T = 20
STEP_NS = 20_000_000
BASE_NS = 10_000_000_000  # room for a clock that jumps back


def arrays(seed: int, length: int = T) -> dict[str, np.ndarray]:
    """Smooth joint values with grippers inside [0, 1] and an object pose (T+1 observations)."""
    rng = np.random.default_rng(seed)
    qpos = np.cumsum(rng.normal(scale=0.02, size=(length + 1, 14)), axis=0)
    qpos[:, [6, 13]] = rng.uniform(0.2, 0.8, size=(length + 1, 2))
    pose = np.tile([0.1, 0.5, 0.02, 1.0, 0.0, 0.0, 0.0], (length + 1, 1))
    return {"qpos": qpos, "qvel": rng.normal(size=(length + 1, 14)),
            "actions": qpos[:length] + 0.01, "object_pose": pose + rng.normal(0, 1e-3, pose.shape)}


def stamps(length: int = T) -> np.ndarray:
    return BASE_NS + np.arange(length + 1, dtype=np.int64) * STEP_NS


def demo(root: Path, eid: str, task: str, seed: int, **kw) -> Path:
    """A good demo (or, with ``kind="rollout"`` and ``success``, a labeled rollout)."""
    a = {**arrays(seed), **kw.pop("arrays", {})}
    return write_episode(root.parent, root.name, eid, kind=kw.pop("kind", F.KIND_DEMO),
                         task=task, timestamps_ns=kw.pop("timestamps_ns", stamps()), **a, **kw)


def good_dataset(root: Path, demos_per_task: int = 2, rollouts_per_task: int = 0) -> list[str]:
    """Good demos (and labeled rollouts, alternating success/failure); returns the demo ids."""
    ids = []
    for k, task in enumerate(TASKS):
        for i in range(demos_per_task):
            ids.append(f"demo-{task}-{i:04d}")
            demo(root, ids[-1], task, seed=10 * k + i)
        for i in range(rollouts_per_task):
            demo(root, f"rollout-{task}-{i:04d}", task, seed=100 + 10 * k + i, kind="rollout",
                 success=i % 2 == 0)
    return ids


def edit_facts(bag: Path, **changes) -> None:
    """Rewrite metadata.yaml's custom_data (a value None removes the key)."""
    meta_path = bag / "metadata.yaml"
    doc = yaml.safe_load(meta_path.read_text())
    custom = doc["rosbag2_bagfile_information"]["custom_data"]
    for key, value in changes.items():
        key = "athena." + key
        if value is None:
            custom.pop(key, None)
        else:
            custom[key] = value
    meta_path.write_text(yaml.safe_dump(doc, sort_keys=False))


def raw_bag(root: Path, eid: str, step: Callable[[EpisodeWriter, int, int], None],
            length: int = T, kind: str = F.KIND_DEMO) -> Path:
    """A bag written message by message: ``step(writer, t, stamp_ns)`` for every step."""
    with EpisodeWriter(root.parent, root.name, eid, kind=kind, task=TASKS[0]) as writer:
        for t, ts in enumerate(stamps(length)[:length]):
            step(writer, t, int(ts))
    return root / eid


def write_step(writer: EpisodeWriter, t: int, ts: int, a: dict[str, np.ndarray], *,
               left: bool = True, right: bool = True, action: bool = True,
               action_pos: np.ndarray | None = None, left_pos: np.ndarray | None = None) -> None:
    if left:
        pos = a["qpos"][t, :7] if left_pos is None else left_pos
        writer.write_raw(LEFT_JOINT_STATES, JOINT_STATE_TYPE,
                         joint_state_cdr(LEFT_JOINT_NAMES, pos, ts), ts)
    if right:
        writer.write_raw(RIGHT_JOINT_STATES, JOINT_STATE_TYPE,
                         joint_state_cdr(RIGHT_JOINT_NAMES, a["qpos"][t, 7:], ts), ts)
    writer.write_raw(OBJECT_POSE, POSE_STAMPED_TYPE, pose_stamped_cdr(a["object_pose"][t], ts),
                     ts)
    if not action:
        return
    pos = a["actions"][t] if action_pos is None else action_pos
    writer.write_raw(ACTION, JOINT_STATE_TYPE, joint_state_cdr(JOINT_NAMES, pos, ts), ts)


# ---- the bad entries ------------------------------------------------------------------------

def fact_list(root: Path) -> None:
    edit_facts(demo(root, "demo-bad", TASKS[0], 99), length=[1, 2])


def fact_int(root: Path) -> None:
    edit_facts(demo(root, "demo-bad", TASKS[0], 99), task=7)


def no_task(root: Path) -> None:
    edit_facts(demo(root, "demo-bad", TASKS[0], 99), task=None)


def kind_teleop(root: Path) -> None:
    edit_facts(demo(root, "demo-bad", TASKS[0], 99), kind="teleop")


def label_maybe(root: Path) -> None:
    path = demo(root, "rollout-bad", TASKS[0], 99, kind="rollout", success=True)
    edit_facts(path, label="maybe")


def positions_short(root: Path, n: int = 13) -> None:
    a = arrays(99)
    raw_bag(root, "demo-bad", lambda w, t, ts: write_step(
        w, t, ts, a, action_pos=a["actions"][t][:n] if t == 5 else None))


def positions_none(root: Path) -> None:
    positions_short(root, 0)


def positions_long(root: Path) -> None:
    a = arrays(99)
    raw_bag(root, "demo-bad", lambda w, t, ts: write_step(
        w, t, ts, a, left_pos=np.append(a["qpos"][t, :7], 0.3) if t == 3 else None))


def nan_action(root: Path) -> None:
    a = arrays(99)
    a["actions"][7, 2] = np.nan
    demo(root, "demo-bad", TASKS[0], 99, arrays=a)


def inf_state(root: Path) -> None:
    a = arrays(99)
    a["qpos"][4, 9] = np.inf
    demo(root, "demo-bad", TASKS[0], 99, arrays=a)


def nan_rollout(root: Path) -> None:
    a = arrays(99)
    a["qvel"][2, 1] = np.nan
    demo(root, "rollout-bad", TASKS[0], 99, arrays=a, kind="rollout", success=False)


def clock_back(root: Path) -> None:
    ts = stamps()
    ts[T // 2:] -= 2 * 10**9  # the clock jumps back 2 s mid-episode
    demo(root, "demo-bad", TASKS[0], 99, timestamps_ns=ts)


def stamps_equal(root: Path) -> None:
    demo(root, "demo-bad", TASKS[0], 99, timestamps_ns=np.full(T + 1, BASE_NS))


def stamps_swapped(root: Path) -> None:
    ts = stamps()
    ts[[5, 6]] = ts[[6, 5]]
    demo(root, "demo-bad", TASKS[0], 99, timestamps_ns=ts)


def clock_gap(root: Path) -> None:
    ts = stamps()
    ts[T // 2:] += 60 * 10**9  # a minute of nothing
    demo(root, "demo-bad", TASKS[0], 99, timestamps_ns=ts)


def duplicate_id(root: Path) -> None:
    edit_facts(demo(root, "demo-bad", TASKS[0], 99), episode_id="demo-bad-twin")
    edit_facts(demo(root, "demo-bad-2", TASKS[0], 98), episode_id="demo-bad-twin")


def id_of_a_demo(root: Path) -> None:
    path = demo(root, "rollout-bad", TASKS[0], 99, kind="rollout", success=True)
    edit_facts(path, episode_id=f"demo-{TASKS[0]}-0000")


def truncated_mcap(root: Path) -> None:
    path = demo(root, "demo-bad", TASKS[0], 99)
    (mcap,) = path.glob("*.mcap")
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])


def metadata_garbage(root: Path) -> None:
    (demo(root, "demo-bad", TASKS[0], 99) / "metadata.yaml").write_text("{[: not yaml")


#: name -> (builder, regex of the skip reason), for a dataset where the bad entry is skipped.
SKIPPED: dict[str, tuple[Callable[[Path], None], str]] = {
    "custom_data value a list": (fact_list, r"demo-bad.*custom_data 'athena.length' is a list"),
    "custom_data value an int": (fact_int, r"demo-bad.*custom_data 'athena.task' is a int"),
    "a demo naming no task among others": (no_task, r"demo-bad: names no task"),
    "kind teleop": (kind_teleop, r"demo-bad.*unknown athena.kind 'teleop'"),
    "label maybe": (label_maybe, r"rollout-bad.*unknown athena.label 'maybe'"),
    "13 positions for 14 names": (positions_short,
                                  r"demo-bad.*/action message 5 has 13 positions for 14"),
    "0 positions for 14 names": (positions_none,
                                 r"demo-bad.*/action message 5 has 0 positions for 14"),
    "8 positions for 7 names": (positions_long, r"demo-bad.*joint_states message 3 has 8 pos"),
    "NaN in a demo's actions": (nan_action, r"episode demo-bad .*non-finite actions.*sample 7"),
    "inf in a demo's states": (inf_state, r"episode demo-bad .*non-finite qpos.*sample 4"),
    "NaN in a labeled rollout": (nan_rollout, r"episode rollout-bad .*non-finite qvel"),
    "clock jumps back 2 s": (clock_back, r"demo-bad.*sample 10 goes back 1.980 s"),
    "all-equal stamps": (stamps_equal, r"demo-bad.*sample 1 repeats the stamp of sample 0"),
    "swapped stamps": (stamps_swapped, r"demo-bad.*sample 6 goes back 0.020 s"),
    "clock jumps 60 s forward": (clock_gap, r"demo-bad.*jumps 60.0[0-9]* s forward at sample 10"),
    "truncated MCAP": (truncated_mcap, r"demo-bad.*unreadable bag"),
    "metadata.yaml not YAML": (metadata_garbage, r"demo-bad/metadata.yaml: unreadable"),
}

#: name -> (builder, regex of the refusal of the whole dataset).
REFUSED: dict[str, tuple[Callable[[Path], None], str]] = {
    "two directories, one id": (duplicate_id,
                                r"'demo-bad-twin' is claimed by both .*demo-bad and .*demo-bad-2"),
    "a rollout with a demo's id": (id_of_a_demo,
                                   r"'demo-lift_left-0000' is claimed by both .*rollout-bad"),
}


def tree_digest(root: Path) -> dict[str, str]:
    """SHA-256 of every file under ``root`` (relative path -> digest)."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}
