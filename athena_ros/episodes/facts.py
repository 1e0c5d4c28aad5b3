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
  not written), the larger of the sequence numbers' count and, on a steady stream, its header
  stamps' (``athena.lost_method.<topic>``: exact | stamps); ``athena.max_gap_s.<topic>``: a
  camera's longest stretch lost (past the recorder's ``max_camera_gap_s`` it is in
  ``athena.warnings``); ``athena.incomplete``: the recording ended by a crash or a write error.
- ``athena.latency_ms.<topic>``: JSON latency percentiles (publication to reception, ms);
  ``athena.warnings``: what the recorder warned of (losses, control topics arriving late:
  latency p99 past its ``latency_warn_ms``); ``athena.start_ns`` / ``athena.stop_ns``: the span.
- ``athena.source_episode_id``, ``athena.source_range``: an episode ``export`` cut from a kept
  stretch of another (``athena_ros.curation.trim``): the source's id, and JSON of the range
  (``frames`` [start, stop) of the source as curated, ``time_ns`` [first, last] sample's bag
  time, ``stretch``: its index among the demo's kept stretches, ``score``).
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

KEY_SOURCE_EPISODE_ID = "athena.source_episode_id"
KEY_SOURCE_RANGE = "athena.source_range"

KEY_LOST_ACTION = "athena.lost./action"
KEY_INCOMPLETE = "athena.incomplete"
KEY_WARNINGS = "athena.warnings"


def flag_reason(custom_data: dict[str, str]) -> str | None:
    """Why an episode is flagged (``/action`` messages lost, recording cut short, the
    recorder's warnings: losses on any topic, late control topics), or None."""
    try:
        lost = int(custom_data.get(KEY_LOST_ACTION, "0"))
    except ValueError:
        return f"unreadable {KEY_LOST_ACTION}"
    reasons = [f"{lost} /action messages lost"] if lost else []
    if "athena.tail_cut./action" in custom_data:
        reasons.append("recording stopped behind the robot")
    if custom_data.get(KEY_INCOMPLETE) == "true":
        reasons.append("incomplete recording")
    # the /action losses are said above already
    warned = [w for w in custom_data.get(KEY_WARNINGS, "").split("; ")
              if w and not (w.startswith("/action: ") and w.endswith(("lost", "save)")))]
    if warned:
        reasons.append(f"recorder warned: {'; '.join(warned)}")
    return "; ".join(reasons) or None


KIND_DEMO = "demo"
KIND_ROLLOUT = "rollout"
KINDS: frozenset[str] = frozenset({KIND_DEMO, KIND_ROLLOUT})

LABEL_SUCCESS = "success"
LABEL_FAILURE = "failure"
SOURCE_OPERATOR = "operator"
SOURCE_AUTO = "auto"
LABELS: frozenset[str] = frozenset({LABEL_SUCCESS, LABEL_FAILURE})


def check_facts(custom: object, where: str) -> dict[str, str]:
    """``custom_data`` as a str -> str dict, refused (``ValueError`` naming the key) when a
    value is not a string, or kind, label or length is not one this project writes."""
    if custom is None:
        return {}
    if not isinstance(custom, dict):
        raise ValueError(f"{where}: custom_data is a {type(custom).__name__}, expected a mapping")
    for key, value in custom.items():
        if not isinstance(key, str) or not isinstance(value, str):
            raise ValueError(
                f"{where}: custom_data {key!r} is a {type(value).__name__} ({value!r:.60}), "
                "rosbag2 custom_data values are strings"
            )
    checks = ((KEY_KIND, KINDS), (KEY_LABEL, LABELS))
    for key, allowed in checks:
        if key in custom and custom[key] not in allowed:
            raise ValueError(
                f"{where}: unknown {key} {custom[key]!r}; expected one of {sorted(allowed)}"
            )
    if KEY_LENGTH in custom and not custom[KEY_LENGTH].isdigit():
        raise ValueError(f"{where}: {KEY_LENGTH} {custom[KEY_LENGTH]!r} is not a sample count")
    return dict(custom)
