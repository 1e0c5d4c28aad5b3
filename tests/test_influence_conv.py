"""Kronecker features of nn.Conv1d / nn.Conv2d layers equal the exact counterpart: plain
per-sample autograd gradients times the explicit projection ``P_in ⊗ P_out`` (LoGRA's
convolution treatment: the weight gradient sums error x unfolded patch over output positions).
"""

from __future__ import annotations

import logging

import pytest
import torch
from test_influence_adapters import FlowAdapter, make_episode
from torch import nn

from athena_ros.influence.adapter import draw_noise
from athena_ros.influence.config import ProjectionConfig
from athena_ros.influence.dense import dense_features
from athena_ros.influence.featurize import KroneckerFeaturizer

CAM, IMG_H, IMG_W = 2, 7, 9
HORIZON, ACT = 6, 3


class ConvVelocity(nn.Module):
    """A conv image encoder (obs = a flattened 2-channel image) and a Conv1d over the chunk."""

    def __init__(self) -> None:
        super().__init__()
        self.enc1 = nn.Conv2d(CAM, 4, 3, stride=2, padding=1)
        self.enc2 = nn.Conv2d(4, 5, (2, 3), dilation=(1, 2), padding_mode="reflect", padding=1,
                              bias=False)
        self.temporal = nn.Conv1d(ACT + 1, 6, 3, padding="same")
        self.temporal2 = nn.Conv1d(6, 4, 2, stride=2)
        self.depthwise = nn.Conv1d(4, 4, 1, groups=4)  # grouped: not projected
        self.head = nn.Linear(4 * (HORIZON // 2) + 5, HORIZON * ACT)

    def forward(self, obs, x, tau):
        n = x.shape[0]
        img = obs.reshape(n, CAM, IMG_H, IMG_W)
        f = torch.tanh(self.enc2(torch.tanh(self.enc1(img)))).mean(dim=(2, 3))
        seq = torch.cat([x, tau[:, None, None].expand(n, HORIZON, 1)], dim=-1).transpose(1, 2)
        h = torch.tanh(self.depthwise(torch.tanh(self.temporal2(torch.tanh(self.temporal(seq))))))
        return self.head(torch.cat([h.flatten(1), f], dim=1)).reshape(x.shape)


def conv_setup():
    torch.manual_seed(3)
    model = ConvVelocity().double()
    episodes = {
        f"ep{i}": make_episode(f"ep{i}", 2 + i, CAM * IMG_H * IMG_W, HORIZON, ACT, 40 + i)
        for i in range(3)
    }
    return FlowAdapter(model, HORIZON, ACT), episodes


def _samples(adapter, episodes):
    return [s for ep in episodes.values() for s in adapter.episode_samples(ep)]


def autograd_projected(adapter, feat, sample, objective, num_draws, seed):
    """Plain autograd on one sample alone, then ``(P_in ⊗ P_out)^T vec([dW | db])``."""
    model = adapter.model
    tau, eps = draw_noise([sample.sample_id], num_draws, adapter.noise_shape, seed,
                          dtype=torch.float64)
    model.zero_grad()
    getattr(adapter, objective)(adapter.collate([sample]), tau, eps).sum().backward()
    parts = []
    for layer in feat.layers:
        m = layer.module
        g = m.weight.grad.reshape(m.weight.shape[0], -1)
        if m.bias is not None:
            g = torch.cat([g, m.bias.grad[:, None]], dim=1)
        omega = torch.kron(layer.p_in, layer.p_out)  # rows: column-major vec of g
        parts.append(g.T.reshape(-1) @ omega)
    return torch.cat(parts)


@pytest.mark.parametrize("objective", ["training_loss", "test_quantity"])
def test_conv_kronecker_equals_autograd_times_explicit_projection(objective):
    adapter, episodes = conv_setup()
    feat = KroneckerFeaturizer(adapter.model, ProjectionConfig(k_in=3, k_out=2, seed=4))
    names = [layer.name for layer in feat.layers]
    assert names == ["enc1", "enc2", "temporal", "temporal2", "head"]
    samples = _samples(adapter, episodes)
    reference = torch.stack([autograd_projected(adapter, feat, s, objective, 3, 9)
                             for s in samples])
    for batch_size in (1, 4, len(samples)):
        kron = torch.cat([feat.features(adapter, samples[i : i + batch_size], objective, 3, 9)
                          for i in range(0, len(samples), batch_size)])
        torch.testing.assert_close(kron, reference, rtol=1e-9, atol=1e-11)
    dense = dense_features(adapter, feat.layers, samples, objective, 3, 9)
    torch.testing.assert_close(dense, reference, rtol=1e-9, atol=1e-11)


def test_conv_full_projection_recovers_the_weight_gradient():
    adapter, episodes = conv_setup()
    model = adapter.model
    d_in = model.enc1.weight[0].numel() + 1
    cfg = ProjectionConfig(k_in=d_in, k_out=model.enc1.out_channels, layers=["enc1"])
    feat = KroneckerFeaturizer(model, cfg)
    sample = _samples(adapter, episodes)[:1]
    phi = feat.features(adapter, sample, "training_loss", 2, 0)[0]
    layer = feat.layers[0]
    m = phi.reshape(cfg.k_in, cfg.k_out).T
    grad_mat = torch.linalg.solve(layer.p_out.T, torch.linalg.solve(layer.p_in.T, m.T).T)
    tau, eps = draw_noise([sample[0].sample_id], 2, adapter.noise_shape, 0, dtype=torch.float64)
    model.zero_grad()
    adapter.training_loss(adapter.collate(sample), tau, eps).sum().backward()
    expect = torch.cat([model.enc1.weight.grad.reshape(4, -1), model.enc1.bias.grad[:, None]], 1)
    torch.testing.assert_close(grad_mat, expect, rtol=1e-8, atol=1e-10)


def test_conv_coverage_is_logged_with_the_grouped_conv_left_out(caplog):
    adapter, _ = conv_setup()
    with caplog.at_level(logging.INFO, logger="athena_ros.influence.featurize"):
        KroneckerFeaturizer(adapter.model, ProjectionConfig(k_in=2, k_out=2))
    model = adapter.model
    total = sum(p.numel() for p in model.parameters())
    covered = total - sum(p.numel() for p in model.depthwise.parameters())
    assert "projecting 5 layers" in caplog.text
    assert f"{covered} of {total} parameters" in caplog.text
    assert "not projected: depthwise" in caplog.text
