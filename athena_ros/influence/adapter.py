"""The policy-agnostic view the influence engine has of a policy.

Our flow-matching policy is one adapter (``athena_ros.policy.adapter``); a team's own torch
policy plugs in beside it through :mod:`athena_ros.influence.plugins` (``--adapter``).

A policy plugs in by implementing ``InfluenceAdapter``. The engine draws the Monte-Carlo
noise of App. A.1 itself (``draw_noise``): ``tau ~ U(0, 1)`` and ``eps ~ N(0, I)``, seeded per
sample from ``(seed, crc32(sample_id))``, so a sample's feature never depends on its batch.

Test quantity of the rollouts (``FeaturizeConfig.test_quantity``): ``square_flow`` uses
``test_quantity``; ``rollout_loss`` uses ``training_loss`` on the rollout's own samples, whose
chunks are the actions the policy executed (CUPID's loss on the actions taken).

Contract for the featurizer's hooks (``featurize.KroneckerFeaturizer``):

* ``training_loss`` / ``test_quantity`` return one value per sample, NOT scaled by the batch
  size; the engine back-propagates their SUM, so the error reaching a layer for sample b is
  exactly the gradient of sample b's own loss.
* Samples must not interact inside the model (no batch norm in training mode, no
  cross-sample attention), and every projected layer must see samples on its leading
  dimension in sample-major order: inputs of shape ``(B, ...)`` or ``(B * M, ...)`` with the M
  draws of sample b contiguous.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np
import torch


class Sample(Protocol):
    sample_id: str  # unique across the dataset, e.g. f"{episode_id}:{t}"


class InfluenceAdapter(Protocol):
    model: torch.nn.Module
    noise_shape: tuple[int, ...]  # shape of one eps draw for one sample, e.g. (H, action_dim)

    def episode_samples(self, episode: Any) -> list[Sample]:
        """The samples z = (s_t, a_{t:t+H}) of one episode."""
        ...

    def collate(self, samples: Sequence[Sample]) -> dict[str, torch.Tensor]:
        """Batch tensors, first dim B."""
        ...

    def training_loss(
        self, batch: dict[str, torch.Tensor], tau: torch.Tensor, eps: torch.Tensor
    ) -> torch.Tensor:
        """Per-sample flow-matching loss (App. A.1), shape (B,).

        Mean over the M draws of ``||v(x_tau, s, tau) - (eps - a)||^2`` with
        ``x_tau = tau * eps + (1 - tau) * a``; tau: (B, M), eps: (B, M, *noise_shape).
        """
        ...

    def test_quantity(
        self, batch: dict[str, torch.Tensor], tau: torch.Tensor, eps: torch.Tensor
    ) -> torch.Tensor:
        """Per-sample square-flow surrogate f_sf (App. A.1), shape (B,): mean of ``||v||^2``."""
        ...


OBJECTIVES = ("training_loss", "test_quantity")


def keyed_rng(seed: int, key: str) -> np.random.Generator:
    """A generator seeded by ``(seed, crc32(key))`` (numpy SeedSequence keeps both in full)."""
    return np.random.default_rng([int(seed), zlib.crc32(key.encode("utf-8"))])


def draw_noise(
    sample_ids: Sequence[str],
    num_draws: int,
    noise_shape: tuple[int, ...],
    seed: int,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str = "cpu",
) -> tuple[torch.Tensor, torch.Tensor]:
    """The M (tau, eps) draws of each sample: tau (B, M) ~ U(0, 1), eps (B, M, *noise_shape).

    Each sample's draws come from its own generator, ``keyed_rng(seed, sample_id)``, so they
    are the same whichever batch the sample sits in and in every model evaluation.
    """
    taus, epss = [], []
    for sid in sample_ids:
        rng = keyed_rng(seed, sid)
        taus.append(rng.random(num_draws))
        epss.append(rng.standard_normal((num_draws, *noise_shape)))
    tau = torch.from_numpy(np.stack(taus)).to(device=device, dtype=dtype)
    eps = torch.from_numpy(np.stack(epss)).to(device=device, dtype=dtype)
    return tau, eps


def objective_fn(adapter: InfluenceAdapter, objective: str):
    """The adapter's bound method for ``objective`` ('training_loss' or 'test_quantity')."""
    if objective not in OBJECTIVES:
        raise ValueError(f"unknown objective {objective!r}; expected one of {OBJECTIVES}")
    return getattr(adapter, objective)
