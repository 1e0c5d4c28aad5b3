"""FlowMatchingAdapter: the influence adapter protocol over our policy."""

from __future__ import annotations

import numpy as np
import torch

from athena_ros.policy.adapter import FlowMatchingAdapter
from athena_ros.policy.data import TrainingSet, action_chunks
from athena_ros.policy.flow import flow_matching_loss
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


def test_adapter_sees_the_training_objective() -> None:
    """The influence engine must differentiate the objective the policy was trained on: the
    adapter's batch equals the training set's normalized rows, and its per-sample loss, on the
    same samples and (tau, eps), equals the loss `train_policy` minimizes."""
    episodes = [synthetic_episode(t, s, length=9) for t in ("lift_left", "lift_right")
                for s in (0, 1)]
    torch.manual_seed(0)
    model = FlowMatchingPolicy(tiny_config())
    data = TrainingSet.from_episodes(episodes, model.config.horizon)
    model.set_normalization(*data.statistics(model))
    assert (model.act_std != 1).all() and (model.act_mean != 0).any()  # normalization matters
    full = data.normalized(model)
    adapter = FlowMatchingAdapter(model)
    samples = [s for ep in episodes for s in adapter.episode_samples(ep)]
    batch = adapter.collate(samples)
    assert sorted(batch) == sorted(full)
    for key in full:
        torch.testing.assert_close(batch[key], full[key], rtol=1e-6, atol=1e-6)

    idx = torch.tensor([3, 0, 17, 30, 8])  # a minibatch as training draws it
    gen = torch.Generator().manual_seed(1)
    h, a = model.config.horizon, model.config.action_dim
    tau = torch.rand(len(idx), 1, generator=gen)
    eps = torch.randn(len(idx), 1, h, a, generator=gen)
    trained = flow_matching_loss(model, {k: v[idx] for k, v in full.items()}, tau, eps)
    seen = adapter.training_loss(adapter.collate([samples[i] for i in idx]), tau, eps)
    torch.testing.assert_close(seen, trained, rtol=1e-5, atol=1e-6)
    # and that is the per-sample definition of App. A.1 on the training rows
    x = tau[..., None, None] * eps + (1 - tau[..., None, None]) * full["actions"][idx, None]
    v = model(x[:, 0], full["obs"][idx], full["task"][idx], tau[:, 0])
    by_hand = (v - (eps[:, 0] - full["actions"][idx])).square().sum(dim=(-2, -1))
    torch.testing.assert_close(seen, by_hand, rtol=1e-5, atol=1e-6)
