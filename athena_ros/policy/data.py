"""Samples ``z = (s_t, a_{t:t+H})`` from episodes, and the batched training set.

Chunks that run past the end of an episode are padded by repeating the episode's last action
(the robot holds its final target), so every step t of an episode yields one sample. The
observation is what the policy's spec (``config.observation``) names: the state vector and,
with cameras, the step's images (uint8, channels first).
"""

from __future__ import annotations

from collections.abc import Sequence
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


@dataclass
class TrainingSet:
    """All samples of a set of episodes as raw tensors (N, D), (N, H, A), task names and,
    with cameras, images (N, n_cam, 3, H, W) uint8."""

    obs: torch.Tensor
    actions: torch.Tensor
    tasks: list[str]
    images: torch.Tensor | None = None

    @classmethod
    def from_episodes(
        cls, episodes: Sequence[Episode], horizon: int, spec: ObservationSpec | None = None
    ) -> TrainingSet:
        if not episodes:
            raise ValueError("no episodes to train on")
        spec = spec or ObservationSpec()
        obs = np.concatenate([e.state(spec) for e in episodes])
        chunks = np.concatenate([action_chunks(e.actions, horizon) for e in episodes])
        tasks = [e.task for e in episodes for _ in range(e.length)]
        images = (torch.as_tensor(np.concatenate([e.image_stack(spec) for e in episodes]))
                  if spec.cameras else None)
        return cls(
            torch.as_tensor(obs, dtype=torch.float32),
            torch.as_tensor(chunks, dtype=torch.float32),
            tasks,
            images,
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
