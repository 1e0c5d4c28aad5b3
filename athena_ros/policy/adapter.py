"""``FlowMatchingAdapter``: our policy as the influence engine sees it (InfluenceAdapter).

Samples are ``z = (s_t, a_{t:t+H})`` of an episode, one per step; chunks running past the end
are padded by repeating the last action. Batches are normalized with the policy's statistics.
``training_loss`` and ``test_quantity`` are the per-sample objectives of App. A.1, the same
code the policy is trained with (``athena_ros.policy.flow``).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from athena_ros.episodes import Episode
from athena_ros.policy import data, flow
from athena_ros.policy.model import FlowMatchingPolicy


class FlowMatchingAdapter:
    """Influence adapter over a :class:`FlowMatchingPolicy` (structural InfluenceAdapter)."""

    def __init__(self, model: FlowMatchingPolicy) -> None:
        self.model = model
        self.noise_shape: tuple[int, ...] = (model.config.horizon, model.config.action_dim)

    @classmethod
    def from_checkpoint(cls, checkpoint: str) -> FlowMatchingAdapter:
        from athena_ros.policy.checkpoint import load_policy

        return cls(load_policy(checkpoint))

    def episode_samples(self, episode: Episode) -> list[data.PolicySample]:
        """All samples of ``episode``; ``sample_id`` is ``f"{episode_id}:{t}"``."""
        c = self.model.config
        return data.episode_samples(episode, c.horizon, c.observation)

    def collate(self, samples: Sequence[data.PolicySample]) -> dict[str, torch.Tensor]:
        """Normalized ``obs`` (B, D), one-hot ``task`` (B, K), ``actions`` (B, H, A) and, with
        cameras, ``images`` (B, n_cam, 3, H, W) uint8."""
        return data.collate(self.model, samples)

    def training_loss(
        self, batch: dict[str, torch.Tensor], tau: torch.Tensor, eps: torch.Tensor
    ) -> torch.Tensor:
        """(B,) mean over the M draws of ``||v(x_tau, s, tau) - (eps - a)||^2``."""
        return flow.flow_matching_loss(self.model, batch, tau, eps)

    def test_quantity(
        self, batch: dict[str, torch.Tensor], tau: torch.Tensor, eps: torch.Tensor
    ) -> torch.Tensor:
        """(B,) mean over the M draws of ``||v(x_tau, s, tau)||^2`` (square flow)."""
        return flow.square_flow(self.model, batch, tau, eps)
