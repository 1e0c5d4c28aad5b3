"""Episode facts stored in the bag's ``custom_data`` (README "Curating your own robot's bags").

rosbag2 ``custom_data`` is a string -> string map, so every value is a string; structured
values (label history, simulator ground truth) are JSON. Keys:

- ``athena.episode_id``, ``athena.dataset``, ``athena.kind`` (demo | rollout), ``athena.task``
- ``athena.length``: number of samples, i.e. ``/action`` messages
- ``athena.label`` (success | failure, rollouts only, absent until known),
  ``athena.label_source`` (operator | auto), ``athena.label_history`` (JSON list)
- ``athena.sim_ground_truth``: JSON written by the simulator (defect kind, seed, ...);
  curation never reads it, only evaluation of curation does.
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

KIND_DEMO = "demo"
KIND_ROLLOUT = "rollout"
KINDS: frozenset[str] = frozenset({KIND_DEMO, KIND_ROLLOUT})

LABEL_SUCCESS = "success"
LABEL_FAILURE = "failure"
SOURCE_OPERATOR = "operator"
SOURCE_AUTO = "auto"
