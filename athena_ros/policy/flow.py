"""The flow-matching objectives of App. A.1 — the one definition used by training and influence.

Batch tensors (normalized): ``obs`` (B, D), ``task`` (B, K) one-hot, ``actions`` (B, H, A),
and ``images`` (B, n_cam, 3, H, W) uint8 for a policy with cameras.
Monte-Carlo draws: ``tau`` (B, M) in [0, 1], ``eps`` (B, M, H, A) ~ N(0, I).
``x_tau = tau * eps + (1 - tau) * a``; the model sees the B * M rows sample-major (the M draws
of sample b contiguous), so samples never mix inside the model.
"""

from __future__ import annotations

import torch

from athena_ros.policy.model import FlowMatchingPolicy


def _velocity(
    model: FlowMatchingPolicy, batch: dict[str, torch.Tensor], tau: torch.Tensor, eps: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """``v_theta(x_tau, s, tau)`` (B, M, H, A) and the clean chunk ``a`` (B, 1, H, A)."""
    b, m = tau.shape
    a = batch["actions"][:, None]
    t = tau[..., None, None]
    x = t * eps + (1.0 - t) * a
    features = model.features(batch["obs"], batch.get("images"))  # once per sample
    v = model(
        x.reshape(b * m, *x.shape[2:]),
        features.repeat_interleave(m, dim=0),
        batch["task"].repeat_interleave(m, dim=0),
        tau.reshape(b * m),
    )
    return v.reshape(x.shape), a


def flow_matching_loss(
    model: FlowMatchingPolicy, batch: dict[str, torch.Tensor], tau: torch.Tensor, eps: torch.Tensor
) -> torch.Tensor:
    """Per-sample loss (B,): mean over draws of ``||v(x_tau, s, tau) - (eps - a)||^2``."""
    v, a = _velocity(model, batch, tau, eps)
    return (v - (eps - a)).square().sum(dim=(-2, -1)).mean(dim=1)


def square_flow(
    model: FlowMatchingPolicy, batch: dict[str, torch.Tensor], tau: torch.Tensor, eps: torch.Tensor
) -> torch.Tensor:
    """Per-sample test quantity f_sf (B,): mean over draws of ``||v(x_tau, s, tau)||^2``."""
    v, _ = _velocity(model, batch, tau, eps)
    return v.square().sum(dim=(-2, -1)).mean(dim=1)
