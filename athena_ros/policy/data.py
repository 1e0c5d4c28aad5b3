"""Samples ``z = (s_t, a_{t:t+H})`` from episodes, and the batched training set.

Chunks that run past the end of an episode are padded by repeating the episode's last action
(the robot holds its final target), so every step t of an episode yields one sample. The
observation is what the policy's spec (``config.observation``) names: the state vector and,
with cameras, the step's images (uint8, channels first).

A curation inside a demonstration (``curate --granularity segment|weights``) reaches the
training set as :class:`KeptFrames` per episode: the kept ranges of frames and, for weights,
a weight per frame. Each kept range is chunked as an episode of its own (its chunks are padded
with the range's last action, never built across a removed stretch's cut), so training on a
demo's kept stretches in place gives exactly the samples of training on the trimmed export
(``athena-ros export``, one episode per kept stretch). A frame of weight 0 is absent: it
yields no sample (its action still ends the chunks of the frames before it inside its range:
a weight removes a sample, a stretch removes frames).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from athena_ros.episodes import Episode
from athena_ros.episodes.observation import ObservationSpec
from athena_ros.policy.model import FlowMatchingPolicy


def check_demos(episodes: Sequence[Episode], spec: ObservationSpec) -> None:
    """Raise ValueError, naming an example, when a demo names no task (the policy is
    conditioned on it) or lacks the object pose that ``spec`` observes."""
    if untasked := [e.path.name for e in episodes if not e.task]:
        raise ValueError(f"{len(untasked)} demos name no task (e.g. {untasked[0]}); bags "
                         "recorded by other tools need --task TASK")
    if spec.object_pose and (nopose := [e.path.name for e in episodes if e.object_pose is None]):
        raise ValueError(f"--obs asks for the object pose; {nopose[0]} (and {len(nopose) - 1} "
                         "more) has none; use --obs proprio or images")


@dataclass(frozen=True)
class PolicySample:
    """One training or rollout sample; ``sample_id`` is ``f"{episode_id}:{t}"``."""

    sample_id: str
    task: str
    obs: np.ndarray  # (D,) raw state observation s_t
    actions: np.ndarray  # (H, A) raw action chunk a_{t:t+H}
    images: np.ndarray | None = None  # (n_cam, 3, H, W) uint8 of a policy with cameras


def action_chunks(actions: np.ndarray, horizon: int) -> np.ndarray:
    """(T, A) -> (T, H, A): row t is ``a_{t:t+H}``, padded with the last action."""
    t = len(actions)
    idx = np.minimum(np.arange(t)[:, None] + np.arange(horizon)[None, :], t - 1)
    return actions[idx]


def episode_samples(
    episode: Episode, horizon: int, spec: ObservationSpec | None = None
) -> list[PolicySample]:
    """All samples of one episode, in time order, observed as ``spec`` (default the state)."""
    spec = spec or ObservationSpec()
    obs = episode.state(spec)
    images = episode.image_stack(spec) if spec.cameras else None
    chunks = action_chunks(episode.actions, horizon)
    return [
        PolicySample(f"{episode.episode_id}:{t}", episode.task, obs[t], chunks[t],
                     None if images is None else images[t])
        for t in range(episode.length)
    ]


def collate(model: FlowMatchingPolicy, samples: Sequence[PolicySample]) -> dict[str, torch.Tensor]:
    """Normalized batch tensors ``obs`` (B, D), ``task`` (B, K), ``actions`` (B, H, A), and
    ``images`` (B, n_cam, 3, H, W) uint8 for a policy with cameras."""
    dtype, device = model.obs_mean.dtype, model.obs_mean.device
    obs = torch.as_tensor(np.stack([s.obs for s in samples]), dtype=dtype, device=device)
    actions = torch.as_tensor(np.stack([s.actions for s in samples]), dtype=dtype, device=device)
    batch = {
        "obs": model.normalize_obs(obs),
        "task": model.task_onehot([s.task for s in samples]).to(device),
        "actions": model.normalize_actions(model.relative(actions, obs)),
    }
    if model.config.observation.cameras:
        if any(s.images is None for s in samples):
            raise ValueError("the policy observes cameras; a sample has no images")
        batch["images"] = torch.as_tensor(np.stack([s.images for s in samples]), device=device)
    return batch


@dataclass(frozen=True)
class KeptFrames:
    """What training takes of one episode: the frames ``[start, stop)`` of each kept range
    (in order, not overlapping) and, when weighted, a weight in [0, 1] per frame of the
    episode (``frames`` of them)."""

    frames: int  # the episode's length these ranges index
    ranges: tuple[tuple[int, int], ...]
    weights: np.ndarray | None = None  # (frames,) float64

    def __post_init__(self) -> None:
        at = 0
        for start, stop in self.ranges:
            if start < at or stop <= start or stop > self.frames:
                raise ValueError(f"kept ranges must be ordered, non-empty and inside "
                                 f"[0, {self.frames}); got {list(self.ranges)}")
            at = stop
        if self.weights is not None and np.shape(self.weights) != (self.frames,):
            raise ValueError(f"{np.shape(self.weights)} weights for {self.frames} frames")


def _pieces(e: Episode, spec: ObservationSpec, horizon: int, kept: KeptFrames | None
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray]:
    """(obs, chunks, images or None, weights) of one episode's samples: every frame, or
    the kept ranges of ``kept`` each chunked on its own, without the frames of weight 0."""
    obs = e.state(spec)
    images = e.image_stack(spec) if spec.cameras else None
    if kept is None:
        return obs, action_chunks(e.actions, horizon), images, np.ones(e.length)
    if kept.frames != e.length:
        raise ValueError(f"{e.episode_id}: the curation counts {kept.frames} frames, the "
                         f"episode read has {e.length}; read it as the curation did")
    weights = np.ones(e.length) if kept.weights is None else np.asarray(kept.weights, float)
    rows = np.concatenate([np.arange(a, b) for a, b in kept.ranges] or [np.zeros(0, int)])
    chunks = np.concatenate([action_chunks(e.actions[a:b], horizon) for a, b in kept.ranges]
                            or [np.zeros((0, horizon, e.actions.shape[1]))])
    take = weights[rows] > 0
    rows = rows[take]
    return (obs[rows], chunks[take], None if images is None else images[rows],
            weights[rows])


@dataclass
class TrainingSet:
    """All samples of a set of episodes as raw tensors (N, D), (N, H, A), task names and,
    with cameras, images (N, n_cam, 3, H, W) uint8; ``weights`` (N,) the samples' weights
    in the loss, None when all are 1 (the plain mean, as without a curation)."""

    obs: torch.Tensor
    actions: torch.Tensor
    tasks: list[str]
    images: torch.Tensor | None = None
    weights: torch.Tensor | None = None

    @classmethod
    def from_episodes(
        cls, episodes: Sequence[Episode], horizon: int, spec: ObservationSpec | None = None,
        kept: Mapping[str, KeptFrames] | None = None,
    ) -> TrainingSet:
        """The samples of ``episodes``; an episode named in ``kept`` gives only the samples
        of its kept ranges (module docstring), with their weights."""
        if not episodes:
            raise ValueError("no episodes to train on")
        spec = spec or ObservationSpec()
        kept = kept or {}
        parts = [_pieces(e, spec, horizon, kept.get(e.episode_id)) for e in episodes]
        weights = np.concatenate([p[3] for p in parts])
        if not len(weights):
            raise ValueError("the curation keeps no frame of these episodes to train on")
        tasks = [e.task for e, p in zip(episodes, parts, strict=True) for _ in range(len(p[0]))]
        images = (torch.as_tensor(np.concatenate([p[2] for p in parts]))
                  if spec.cameras else None)
        return cls(
            torch.as_tensor(np.concatenate([p[0] for p in parts]), dtype=torch.float32),
            torch.as_tensor(np.concatenate([p[1] for p in parts]), dtype=torch.float32),
            tasks,
            images,
            None if (weights == 1).all() else torch.as_tensor(weights, dtype=torch.float32),
        )

    def __len__(self) -> int:
        return len(self.tasks)

    def statistics(
        self, model: FlowMatchingPolicy
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Mean and std of observations and of the modelled chunks (over samples and steps)."""
        chunks = model.relative(self.actions, self.obs).reshape(-1, self.actions.shape[-1])
        return self.obs.mean(0), self.obs.std(0), chunks.mean(0), chunks.std(0)

    def normalized(self, model: FlowMatchingPolicy) -> dict[str, torch.Tensor]:
        """The whole set as one normalized batch (index it to draw minibatches)."""
        batch = {
            "obs": model.normalize_obs(self.obs),
            "task": model.task_onehot(self.tasks),
            "actions": model.normalize_actions(model.relative(self.actions, self.obs)),
        }
        if self.images is not None:
            batch["images"] = self.images
        return batch
