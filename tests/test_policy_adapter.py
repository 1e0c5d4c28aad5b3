"""FlowMatchingAdapter: the influence adapter protocol over our policy."""

from __future__ import annotations

import numpy as np
import torch

from athena_ros.policy.adapter import FlowMatchingAdapter
from athena_ros.policy.data import action_chunks
from athena_ros.policy.model import FlowMatchingPolicy
from tests.policy_helpers import synthetic_episode, tiny_config


def _adapter() -> FlowMatchingAdapter:
    torch.manual_seed(0)
    return FlowMatchingAdapter(FlowMatchingPolicy(tiny_config()))


def test_action_chunks_pad_with_last_action() -> None:
    actions = np.arange(5, dtype=float)[:, None]
    chunks = action_chunks(actions, 3)
    assert chunks.shape == (5, 3, 1)
    np.testing.assert_array_equal(
        chunks[:, :, 0], [[0, 1, 2], [1, 2, 3], [2, 3, 4], [3, 4, 4], [4, 4, 4]]
    )


def test_samples_and_batch_shapes() -> None:
    adapter = _adapter()
    ep = synthetic_episode("lift_left", 0, length=7)
    samples = adapter.episode_samples(ep)
    assert len(samples) == 7
    assert [s.sample_id for s in samples] == [f"{ep.episode_id}:{t}" for t in range(7)]
    np.testing.assert_array_equal(samples[-1].actions, np.repeat(ep.actions[-1:], 4, axis=0))
    assert adapter.noise_shape == (4, 14)
    batch = adapter.collate(samples)
    assert batch["obs"].shape == (7, 35)
    assert batch["task"].shape == (7, 2)
    assert batch["actions"].shape == (7, 4, 14)
    tau, eps = torch.rand(7, 3), torch.randn(7, 3, *adapter.noise_shape)
    loss = adapter.training_loss(batch, tau, eps)
    sf = adapter.test_quantity(batch, tau, eps)
    assert loss.shape == sf.shape == (7,)
    assert (loss > 0).all() and (sf > 0).all()
    loss.sum().backward()
    assert all(p.grad is not None for p in adapter.model.parameters())


def test_per_sample_values_do_not_depend_on_batch() -> None:
    adapter = _adapter()
    samples = adapter.episode_samples(synthetic_episode("lift_right", 1, length=6))
    tau, eps = torch.rand(6, 2), torch.randn(6, 2, *adapter.noise_shape)
    together = adapter.training_loss(adapter.collate(samples), tau, eps)
    alone = torch.cat(
        [
            adapter.training_loss(adapter.collate([s]), tau[i : i + 1], eps[i : i + 1])
            for i, s in enumerate(samples)
        ]
    )
    torch.testing.assert_close(together, alone)
