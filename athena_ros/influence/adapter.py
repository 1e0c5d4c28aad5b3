"""The policy-agnostic view the influence engine has of a policy.

Our flow-matching policy is one adapter (``athena_ros.policy.adapter``); a team's own torch
policy plugs in beside it through :mod:`athena_ros.influence.plugins` (``--adapter``).

A policy plugs in by implementing ``InfluenceAdapter``. The engine draws the Monte-Carlo
noise of App. A.1 itself (``draw_noise``): ``tau ~ U(0, 1)`` and ``eps ~ N(0, I)``, seeded per
sample from ``(seed, crc32(sample_id))``, so a sample's feature never depends on its batch.

One contract, three policy families. The engine needs two per-sample scalars: the training
loss L(z) whose gradients are the demos' features, and a rollout-side test quantity f whose
gradients are the rollouts' (Eq. 2: ``Psi = -grad f^T H^-1 grad L``, App. A.1). Which f the
rollouts use is ``featurize.test_quantity``: ``square_flow`` calls ``test_quantity``,
``rollout_loss`` calls ``training_loss`` on the rollout's own samples, whose chunks are the
actions the policy executed (CUPID's loss on the actions taken; the shipped default).

* **Flow matching / diffusion** (``noise_shape = (H, action_dim)``, M draws): L is Eq.
  app_flow_loss, ``||v(x_tau, s, tau) - (eps - a)||^2`` averaged over the draws (a diffusion
  policy: its denoising loss ``||eps_hat - eps||^2``); ``test_quantity`` is the paper's
  square-flow surrogate f_sf (Eq. app_square_flow), the mean of ``||v||^2`` (a diffusion
  policy: ``||eps_hat||^2``).
* **Deterministic regression** (ACT-style chunks; ``noise_shape = ()``: no draws, tau and eps
  arrive with shape ``(B, 0)`` and are ignored): L is the chunk regression loss (ACT: L1 over
  the chunk, ``sum |a_hat(s) - a|``); ``test_quantity`` is the square-flow analogue, the squared
  norm of the policy's output ``||a_hat(s)||^2`` (f_sf is the squared norm of the output too,
  with no label needed).
* **Token classification** (VLA-style action tokens; ``noise_shape = ()``): L is the
  cross-entropy of the demo's action tokens, ``-sum_t log p(a_t | s)``; with ``rollout_loss``
  the rollouts' f is the cross-entropy of the executed tokens, ``-log pi(a' | s')``, the
  likelihood CUPID's action influence is defined on and that f_sf stands in for when a
  policy has no closed-form density (App. A.1); ``test_quantity`` is the label-free
  analogue, the squared norm of the predicted distributions ``sum_t ||p(. | s)_t||^2``.

Contract for the featurizer's hooks (``featurize.KroneckerFeaturizer``):

* ``training_loss`` / ``test_quantity`` return one value per sample, NOT scaled by the batch
  size; the engine back-propagates their SUM, so the error reaching a layer for sample b is
  exactly the gradient of sample b's own loss.
* Samples must not interact inside the model (no batch norm in training mode, no
  cross-sample attention), and every projected layer must see samples on its leading
  dimension in sample-major order: inputs of shape ``(B, ...)`` or ``(B * M, ...)`` with the M
  draws of sample b contiguous. ``nn.MultiheadAttention`` may be batch-first or not: its
  projections are given batch-first inputs during featurization (``influence.attention``).
* Projected layers are called as modules (``layer(x)``); a layer whose weights are applied
  functionally, shared or tied is excluded with a warning (``KroneckerFeaturizer.check``).

Optional: ``act(observation) -> action chunk`` lets the engine's rollouts run the policy
(``athena-ros eval --adapter``, the ``policy_runner`` node's ``adapter`` parameter, ``loop
--adapter``): observation is a dict of numpy arrays (``qpos`` (14,), ``qvel`` (14,) and, with
cameras, ``images`` name -> (H, W, 3) uint8; with ``object_pose = True`` the simulator's
``object_pose`` (7,)), the chunk an array ``(H, 14)`` of joint targets, executed from its first
row (``execute`` rows, default the whole chunk).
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
    # Shape of one eps draw for one sample, e.g. (H, action_dim); () for a policy without
    # draws (deterministic regression, token classification): tau and eps are then (B, 0).
    noise_shape: tuple[int, ...]

    def episode_samples(self, episode: Any) -> list[Sample]:
        """The samples z = (s_t, a_{t:t+H}) of one episode."""
        ...

    def collate(self, samples: Sequence[Sample]) -> dict[str, torch.Tensor]:
        """Batch tensors, first dim B."""
        ...

    def training_loss(
        self, batch: dict[str, torch.Tensor], tau: torch.Tensor, eps: torch.Tensor
    ) -> torch.Tensor:
        """Per-sample training loss L(z), shape (B,), the one the policy was trained on.

        Flow matching (App. A.1): mean over the M draws of ``||v(x_tau, s, tau) - (eps - a)||^2``
        with ``x_tau = tau * eps + (1 - tau) * a``; tau: (B, M), eps: (B, M, *noise_shape).
        Deterministic / token policies: the regression or cross-entropy loss (tau, eps empty).
        """
        ...

    def test_quantity(
        self, batch: dict[str, torch.Tensor], tau: torch.Tensor, eps: torch.Tensor
    ) -> torch.Tensor:
        """Per-sample square-flow surrogate f_sf (App. A.1), shape (B,): mean of ``||v||^2``;
        for other families its analogue, the squared norm of the output (module docstring)."""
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
    ``noise_shape == ()`` is a policy without draws: tau and eps are empty, (B, 0).
    """
    if not tuple(noise_shape):
        empty = torch.zeros(len(sample_ids), 0, dtype=dtype, device=device)
        return empty, empty.clone()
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
