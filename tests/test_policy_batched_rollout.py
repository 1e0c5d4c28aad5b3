"""Batched closed-loop evaluation against the sequential rollout it replaces."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from athena_ros.policy.model import FlowMatchingPolicy
from athena_ros.policy.rollout import run_rollout, run_rollouts_batched
from athena_ros.sim import AlohaSim
from tests.policy_helpers import tiny_config

STEPS = 40  # 20 chunks of tiny_config's execute = 2


def test_sample_from_given_noise_equals_seeded_draw() -> None:
    model = FlowMatchingPolicy(tiny_config())
    obs, task = torch.randn(1, 35), model.task_onehot(["lift_left"])
    c = model.config
    drawn = model.sample(obs, task, torch.Generator().manual_seed(7))
    noise = torch.randn((1, c.horizon, c.action_dim), generator=torch.Generator().manual_seed(7))
    assert torch.equal(model.sample(obs, task, noise=noise), drawn)
    with pytest.raises(ValueError, match="shape"):
        model.sample(obs, task, noise=noise[:, :1])


def test_batched_rollouts_follow_the_sequential_ones() -> None:
    """Noise bookkeeping and re-planning match the sequential executor step for step."""
    torch.manual_seed(0)
    model = FlowMatchingPolicy(tiny_config())
    model.act_std.fill_(0.02)  # a gentle (untrained) policy: chunk offsets of a few 0.01 rad
    seeds = [3, 4, 5]
    sequential = []
    for seed in seeds:
        sim = AlohaSim()
        r = run_rollout(model, sim, "lift_left", seed, steps=STEPS)
        sequential.append((r.success, r.ever_succeeded, r.observations[-1].qpos))
    sims = [AlohaSim() for _ in seeds]
    batched = run_rollouts_batched(model, sims, "lift_left", seeds, steps=STEPS)
    for (ok, ever, qpos), (b_ok, b_ever), sim in zip(sequential, batched, sims, strict=True):
        assert (b_ok, b_ever) == (ok, ever)
        np.testing.assert_allclose(sim.observe().qpos, qpos, atol=1e-5)
    # the episodes differ from one another: each follows its own seed's noise and reset
    assert np.abs(sequential[0][2] - sequential[1][2]).max() > 1e-3
