"""A mapping proposed for a bag no installed mapping fits, built from its topics.

JointState topics whose name says they carry commands (leader, master, teleop, command,
action) become the action groups, the others the state groups; within each side the left
arm's topic comes before the right arm's, as ALOHA orders the 14 columns. Joints are the names
of the topic's first message; gripper-like joints get a ``normalize`` placeholder to fill with
their closed and open values. Image topics become the cameras, a PoseStamped topic the object
pose. The result is YAML text with comments saying what to check: a starting point to edit,
never a guess that is used without a person reading it.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence

import yaml

from athena_ros.episodes.topics import POSE_STAMPED_TYPE

_COMMAND = re.compile(r"leader|master|teleop|command|action|target", re.IGNORECASE)
_GRIPPER = re.compile(r"gripper|finger", re.IGNORECASE)


def _side_order(topic: str) -> tuple[int, str]:
    low = topic.lower()
    return (0 if "left" in low else 2 if "right" in low else 1, topic)


def _groups(topics: Sequence[str], joints: Mapping[str, Sequence[str]]) -> list[dict]:
    out = []
    for topic in sorted(topics, key=_side_order):
        names = list(joints[topic])
        group: dict = {"topic": topic, "joints": names}
        grippers = [n for n in names if _GRIPPER.search(n)]
        if grippers:  # ALOHA's gripper columns are 0 closed .. 1 open
            group["normalize"] = {grippers[0]: [0.0, 1.0]}
        out.append(group)
    return out


def propose_mapping(joints: Mapping[str, Sequence[str]], cameras: Sequence[str],
                    types: Mapping[str, str], name: str = "my_robot") -> str:
    """The proposed mapping YAML for a bag with JointState topics ``joints`` (topic -> joint
    names of its first message), image topics ``cameras`` and all topic ``types``."""
    action = [t for t in joints if _COMMAND.search(t)]
    state = [t for t in joints if t not in action]
    data = {
        "name": name,
        "state": _groups(state, joints),
        "action": _groups(action, joints),
        "object_pose": next((t for t, k in types.items() if k == POSE_STAMPED_TYPE), None),
        "cameras": sorted(cameras),
    }
    notes = ["# Proposed by `athena-ros inspect`: check every line before using it.",
             "# state and action need 14 joints each, in ALOHA order (left arm waist ..",
             "# gripper, then the right arm); drop the joints that are not columns."]
    for side in ("state", "action"):
        width = sum(len(g["joints"]) for g in data[side])
        if width != 14:
            notes.append(f"# EDIT: {side} lists {width} joints, a mapping needs 14.")
    if any("normalize" in g for g in data["state"] + data["action"]):
        notes.append("# EDIT: normalize maps a gripper to 0 closed .. 1 open: put its closed "
                     "and open values.")
    return "\n".join(notes) + "\n" + yaml.safe_dump(data, sort_keys=False)
