"""What every reader returns: :class:`Episode`, and the catalog row :class:`EpisodeInfo`.

One :class:`Episode` has one row per sample (``/action`` message, or HDF5 row) whatever the
format it was read from (:mod:`athena_ros.episodes.readers`).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from athena_ros.episodes import facts as F
from athena_ros.episodes.errors import EpisodeError
from athena_ros.episodes.observation import ObservationSpec, image_stack, state_vector
from athena_ros.episodes.topics import OBJECT_POSE

#: Observation layout of :meth:`Episode.observations`: qpos (14), qvel (14), object pose (7).
OBS_DIM = 35


@dataclass(frozen=True)
class Episode:
    """One episode read from its bag. Arrays have one row per sample (``/action`` message)."""

    path: Path
    episode_id: str
    dataset: str
    kind: str
    task: str
    timestamps_ns: np.ndarray  # (T,) int64, bag time of each action
    qpos: np.ndarray  # (T, 14) ALOHA order, grippers normalized (0 closed, 1 open)
    qvel: np.ndarray  # (T, 14) zeros where the joint states carry no velocity
    actions: np.ndarray  # (T, 14) joint-position targets
    object_pose: np.ndarray | None  # (T, 7) xyz + quaternion wxyz, None without the topic
    custom_data: dict[str, str] = field(default_factory=dict)
    warnings: tuple[str, ...] = ()  # what reading found suspicious (e.g. out-of-range values)

    @cached_property
    def content_digest(self) -> str:
        """SHA-256 of everything a curation reads from the episode: id, dataset, kind, task,
        label, the arrays and the images; it changes whenever the episode's data does."""
        h = hashlib.sha256()
        for text in (self.episode_id, self.dataset, self.kind, self.task, self.label or ""):
            h.update(text.encode() + b"\0")
        images = [self.images[c] for c in sorted(self.images)]
        for a in (self.timestamps_ns, self.qpos, self.qvel, self.actions, self.object_pose,
                  *images):
            if a is None:
                h.update(b"none\0")
                continue
            a = np.ascontiguousarray(a)
            h.update(f"{a.dtype}{a.shape}".encode())
            h.update(a.tobytes())
        return h.hexdigest()
    images: dict[str, np.ndarray] = field(default_factory=dict)  # camera -> (T, H, W, 3) uint8
    sync_gaps: dict[str, int] = field(default_factory=dict)  # camera -> samples beyond tolerance

    @property
    def length(self) -> int:
        """Number of samples T."""
        return int(len(self.actions))

    @property
    def label(self) -> str | None:
        """``success`` / ``failure`` for a labeled rollout, else None."""
        return self.custom_data.get(F.KEY_LABEL)

    @property
    def success(self) -> bool | None:
        """The label as a bool (None when unlabeled)."""
        return None if self.label is None else self.label == F.LABEL_SUCCESS

    @property
    def flagged(self) -> str | None:
        """Why the recording is suspect (lost ``/action`` messages, incomplete), or None."""
        return F.flag_reason(self.custom_data)

    @property
    def ground_truth(self) -> dict[str, Any]:
        """Simulator ground truth (defects); for evaluating curation, never for curating."""
        return json.loads(self.custom_data.get(F.KEY_SIM_GROUND_TRUTH, "{}"))

    def observations(self) -> np.ndarray:
        """(T, 35) state observations: concat(qpos, qvel, object_pose) as the simulator's."""
        if self.object_pose is None:
            raise EpisodeError(f"{self.path}: no {OBJECT_POSE} topic, no 35-D observation")
        return np.concatenate([self.qpos, self.qvel, self.object_pose], axis=1)

    def state(self, spec: ObservationSpec) -> np.ndarray:
        """(T, spec.state_dim) state observations of ``spec``."""
        return state_vector(self.qpos, self.qvel, self.object_pose, spec, str(self.path))

    def image_stack(self, spec: ObservationSpec) -> np.ndarray:
        """(T, n_cam, 3, H, W) uint8 images of ``spec.cameras``."""
        return image_stack(self.images, spec, str(self.path))


@dataclass(frozen=True)
class EpisodeInfo:
    """A catalog row: facts from metadata.yaml, or why the episode is unreadable."""

    episode_id: str
    path: Path
    kind: str | None = None
    task: str | None = None
    length: int | None = None
    label: str | None = None
    error: str | None = None
    flagged: str | None = None  # F.flag_reason: lost /action messages, incomplete recording

    @property
    def ok(self) -> bool:
        """True when the episode could be read (as far as it was checked)."""
        return self.error is None
