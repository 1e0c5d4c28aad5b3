"""A token-classification policy (VLA-style action tokens) as a plug-in: each of the 14 joint
targets of the next step is one of ``BINS`` tokens; the observation's joints, binned the same
way, are the input tokens (an ``nn.Embedding``), one self-attention layer mixes them and a head
gives each target token's logits. No noise draws (``noise_shape = ()``).

* Training loss: the cross-entropy of the demo's action tokens, ``-sum_t log p(a_t | s)``.
* Rollout-side quantity: with the shipped ``rollout_loss`` the cross-entropy of the tokens the
  rollout executed, ``-log pi(a' | s')``, the likelihood CUPID's action influence is defined on
  and that the paper's square-flow surrogate stands in for when a policy has no closed-form
  density (App. A.1); ``test_quantity`` (``square_flow``) is the label-free analogue,
  ``sum_t ||p(. | s)_t||^2``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

BINS, ARM = 16, 14


def tokens(x: np.ndarray, low: float = -2.0, high: float = 2.0) -> np.ndarray:
    """Uniform bins of [low, high] (clipped): integer tokens in [0, BINS)."""
    return np.clip(((x - low) / (high - low) * BINS).astype(np.int64), 0, BINS - 1)


class TokenPolicy(nn.Module):
    def __init__(self, width: int = 16, heads: int = 2) -> None:
        super().__init__()
        self.embed = nn.Embedding(BINS, width)
        self.joint = nn.Embedding(ARM, width)  # which joint: one call for the whole batch
        self.attn = nn.MultiheadAttention(width, heads, batch_first=True)
        self.norm = nn.LayerNorm(width)
        self.head = nn.Linear(width, BINS)

    def forward(self, obs_tokens: torch.Tensor) -> torch.Tensor:
        """(N, 14) observation tokens -> (N, 14, BINS) logits of the action tokens."""
        x = self.embed(obs_tokens) + self.joint(torch.arange(ARM, device=obs_tokens.device))
        h, _ = self.attn(x, x, x, need_weights=False)
        return self.head(self.norm(x + h))


@dataclass(frozen=True)
class Sample:
    sample_id: str
    obs: np.ndarray  # (14,) tokens of the joints
    target: np.ndarray  # (14,) tokens of the next joint targets


class TokenAdapter:
    """The InfluenceAdapter of :class:`TokenPolicy`."""

    noise_shape: tuple[int, ...] = ()

    def __init__(self, model: TokenPolicy) -> None:
        self.model = model

    def episode_samples(self, episode: Any) -> list[Sample]:
        obs, act = tokens(np.asarray(episode.qpos)), tokens(np.asarray(episode.actions))
        return [Sample(f"{episode.episode_id}:{t}", obs[t], act[t])
                for t in range(len(episode.actions))]

    def collate(self, samples: Sequence[Sample]) -> dict[str, torch.Tensor]:
        return {"obs": torch.from_numpy(np.stack([s.obs for s in samples])),
                "target": torch.from_numpy(np.stack([s.target for s in samples]))}

    def training_loss(self, batch, tau, eps) -> torch.Tensor:
        logits = self.model(batch["obs"])
        return nn.functional.cross_entropy(logits.transpose(1, 2), batch["target"],
                                           reduction="none").sum(1)

    def test_quantity(self, batch, tau, eps) -> torch.Tensor:
        return self.model(batch["obs"]).softmax(-1).pow(2).sum((1, 2))
