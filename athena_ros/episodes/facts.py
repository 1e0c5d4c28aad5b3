"""Episode facts stored in the bag's ``custom_data`` (README "Curating your own robot's bags").

rosbag2 ``custom_data`` is a string -> string map, so every value is a string; structured
values (label history, simulator ground truth) are JSON. Keys:

- ``athena.episode_id``, ``athena.dataset``, ``athena.kind`` (demo | rollout), ``athena.task``
- ``athena.length``: number of samples, i.e. ``/action`` messages
- ``athena.label`` (success | failure, rollouts only, absent until known),
  ``athena.label_source`` (operator | auto), ``athena.label_history`` (JSON list)
- ``athena.sim_ground_truth``: JSON written by the simulator (defect kind, seed, ...);
  curation never reads it, only evaluation of curation does.
- ``athena.lost.<topic>``: messages of the topic the recorder lost (never received, dropped,
  not written); ``athena.incomplete``: the recording ended by a crash or a write error.
"""

from __future__ import annotations

KEY_EPISODE_ID = "athena.episode_id"
KEY_DATASET = "athena.dataset"
KEY_KIND = "athena.kind"
KEY_TASK = "athena.task"
KEY_LENGTH = "athena.length"
KEY_LABEL = "athena.label"
KEY_LABEL_SOURCE = "athena.label_source"
KEY_LABEL_HISTORY = "athena.label_history"
KEY_SIM_GROUND_TRUTH = "athena.sim_ground_truth"

KEY_LOST_ACTION = "athena.lost./action"
KEY_INCOMPLETE = "athena.incomplete"


def flag_reason(custom_data: dict[str, str]) -> str | None:
    """Why an episode is flagged (``/action`` messages lost, recording cut short), or None."""
    try:
        lost = int(custom_data.get(KEY_LOST_ACTION, "0"))
    except ValueError:
        return f"unreadable {KEY_LOST_ACTION}"
    reasons = [f"{lost} /action messages lost"] if lost else []
    if "athena.tail_cut./action" in custom_data:
        reasons.append("recording stopped behind the robot")
    if custom_data.get(KEY_INCOMPLETE) == "true":
        reasons.append("incomplete recording")
    return "; ".join(reasons) or None


KIND_DEMO = "demo"
KIND_ROLLOUT = "rollout"
KINDS: frozenset[str] = frozenset({KIND_DEMO, KIND_ROLLOUT})

LABEL_SUCCESS = "success"
LABEL_FAILURE = "failure"
SOURCE_OPERATOR = "operator"
SOURCE_AUTO = "auto"
