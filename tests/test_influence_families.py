"""One contract, three policy families: flow/diffusion (draws), deterministic regression and
token classification (``noise_shape = ()``, no draws). Each family's features are the exact
projected per-sample gradients of its own objectives."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from athena_ros.influence.adapter import draw_noise
from athena_ros.influence.config import ProjectionConfig
from athena_ros.influence.featurize import KroneckerFeaturizer
from athena_ros.influence.plugins import PluginError, check_adapter
from tests.plugins import act_policy, token_policy


def episode(eid: str, length: int, seed: int) -> SimpleNamespace:
    rng = np.random.default_rng(seed)
    qpos = np.cumsum(rng.normal(scale=0.3, size=(length, 14)), axis=0)
    return SimpleNamespace(episode_id=eid, length=length, qpos=qpos,
                           qvel=np.gradient(qpos, axis=0), actions=np.roll(qpos, -1, axis=0))


def test_no_draws_is_a_valid_noise_shape() -> None:
    tau, eps = draw_noise(["a", "b", "c"], 4, (), seed=0)
    assert tau.shape == eps.shape == (3, 0)
    adapter = token_policy.TokenAdapter(token_policy.TokenPolicy())
    assert check_adapter(adapter, "token") is adapter
    adapter.noise_shape = (0, 3)
    with pytest.raises(PluginError, match=r"noise_shape \(a tuple of positive ints; \(\) for"):
        check_adapter(adapter, "token")


def _exact(adapter, feat, sample, objective) -> torch.Tensor:
    """Autograd on the sample alone (torch's own attention), each layer's gradient times
    ``P_in ⊗ P_out``."""
    model = adapter.model
    model.zero_grad()
    empty = torch.zeros(1, 0, dtype=torch.float64)
    getattr(adapter, objective)(adapter.collate([sample]), empty, empty).sum().backward()
    grads = {id(p): (p.grad if p.grad is not None else torch.zeros_like(p))
             for p in model.parameters()}
    return torch.cat([layer.gradient_matrix(grads).T.reshape(-1)
                      @ torch.kron(layer.p_in, layer.p_out) for layer in feat.layers])


@pytest.mark.parametrize("family", ["token", "act"])
@pytest.mark.parametrize("objective", ["training_loss", "test_quantity"])
def test_family_features_are_exact(family: str, objective: str) -> None:
    torch.manual_seed(0)
    if family == "token":
        adapter = token_policy.TokenAdapter(token_policy.TokenPolicy().double().eval())
        shared = {"joint"}  # one call for the batch: excluded, named
    else:
        stats = {f"{k}_{s}": [0.0 if s == "mean" else 1.0] * 14
                 for k in ("qpos", "qvel", "act") for s in ("mean", "std")}
        adapter = act_policy.ACTAdapter(
            act_policy.ACTPolicy(width=16, heads=2, ff=32).double().eval(), {"stats": stats})
        shared = {"obs_pos", "queries"}
    samples = adapter.episode_samples(episode("e", 12, 2))[:4]
    feat = KroneckerFeaturizer(adapter.model, ProjectionConfig(k_in=2, k_out=3))
    assert set(feat.check(adapter, samples, 2, 0)) == shared
    assert set(feat.report["excluded"]) == shared
    assert feat.report["by_type"]["MultiheadAttention"]["projected"] == \
        feat.report["by_type"]["MultiheadAttention"]["total"]
    phi = feat.features(adapter, samples, objective, num_draws=2, seed=0)
    for k, sample in enumerate(samples):
        torch.testing.assert_close(phi[k], _exact(adapter, feat, sample, objective),
                                   rtol=1e-9, atol=1e-11)
