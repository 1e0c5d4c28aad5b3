"""Test adapters (fixtures, not shipped code) for the influence engine, and noise tests.

``FlowAdapter`` implements ``athena_ros.influence.adapter.InfluenceAdapter`` around two small
velocity models: an MLP over the flattened action chunk and a block with a sequence
dimension (the action chunk as tokens, with self-attention across tokens).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from athena_ros.influence.adapter import draw_noise


@dataclass(frozen=True)
class ChunkSample:
    sample_id: str
    obs: torch.Tensor  # (obs_dim,)
    actions: torch.Tensor  # (H, A)


class MLPVelocity(nn.Module):
    def __init__(self, obs_dim: int, horizon: int, act_dim: int, hidden: int = 16) -> None:
        super().__init__()
        self.fc1 = nn.Linear(obs_dim + horizon * act_dim + 1, hidden)
        self.fc2 = nn.Linear(hidden, hidden)
        self.head = nn.Linear(hidden, horizon * act_dim)

    def forward(self, obs, x, tau):
        h = torch.cat([obs, x.flatten(1), tau[:, None]], dim=1)
        h = torch.tanh(self.fc2(torch.tanh(self.fc1(h))))
        return self.head(h).reshape(x.shape)


class SeqVelocity(nn.Module):
    """Tokens = actions of the chunk; one attention block and a per-token MLP."""

    def __init__(self, obs_dim: int, act_dim: int, width: int = 12) -> None:
        super().__init__()
        self.embed = nn.Linear(act_dim + 1 + obs_dim, width)
        self.q = nn.Linear(width, width, bias=False)
        self.k = nn.Linear(width, width, bias=False)
        self.v = nn.Linear(width, width)
        self.o = nn.Linear(width, width)
        self.mlp = nn.Linear(width, width)
        self.head = nn.Linear(width, act_dim)

    def forward(self, obs, x, tau):
        n, h, _ = x.shape
        cond = torch.cat([tau[:, None], obs], dim=1)[:, None].expand(n, h, -1)
        z = self.embed(torch.cat([x, cond], dim=-1))
        att = torch.softmax(self.q(z) @ self.k(z).transpose(1, 2) / z.shape[-1] ** 0.5, -1)
        z = z + self.o(att @ self.v(z))
        z = z + torch.tanh(self.mlp(z))
        return self.head(z)


class FlowAdapter:
    """Flow-matching adapter: episodes are dicts ``{"obs": (T, o), "actions": (T, H, A)}``."""

    def __init__(self, model: nn.Module, horizon: int, act_dim: int) -> None:
        self.model = model
        self.noise_shape = (horizon, act_dim)

    def episode_samples(self, episode) -> list[ChunkSample]:
        eid = episode["id"]
        return [
            ChunkSample(f"{eid}:{t}", episode["obs"][t], episode["actions"][t])
            for t in range(episode["obs"].shape[0])
        ]

    def collate(self, samples):
        return {
            "obs": torch.stack([s.obs for s in samples]),
            "actions": torch.stack([s.actions for s in samples]),
        }

    def _velocity(self, batch, tau, eps):
        a = batch["actions"][:, None]
        b, m = tau.shape
        t = tau[..., None, None]
        x = t * eps + (1 - t) * a
        obs = batch["obs"][:, None].expand(b, m, -1).reshape(b * m, -1)
        v = self.model(obs, x.reshape(b * m, *x.shape[2:]), tau.reshape(b * m))
        return v.reshape(x.shape), eps - a

    def training_loss(self, batch, tau, eps):
        v, target = self._velocity(batch, tau, eps)
        return ((v - target) ** 2).sum(dim=(-1, -2)).mean(dim=1)

    def test_quantity(self, batch, tau, eps):
        v, _ = self._velocity(batch, tau, eps)
        return (v**2).sum(dim=(-1, -2)).mean(dim=1)


def make_episode(eid: str, length: int, obs_dim: int, horizon: int, act_dim: int, seed: int,
                 dtype=torch.float64) -> dict:
    gen = torch.Generator().manual_seed(seed)
    return {
        "id": eid,
        "obs": torch.randn(length, obs_dim, generator=gen, dtype=dtype),
        "actions": torch.randn(length, horizon, act_dim, generator=gen, dtype=dtype),
    }


def make_setup(kind: str, dtype=torch.float64, seed: int = 0):
    """(adapter, episodes) for kind 'mlp' or 'seq'."""
    torch.manual_seed(seed)
    obs_dim, horizon, act_dim = 3, 4, 2
    if kind == "mlp":
        model = MLPVelocity(obs_dim, horizon, act_dim)
    else:
        model = SeqVelocity(obs_dim, act_dim)
    model = model.to(dtype)
    episodes = {
        f"ep{i}": make_episode(f"ep{i}", 3 + i, obs_dim, horizon, act_dim, seed + 10 + i, dtype)
        for i in range(3)
    }
    return FlowAdapter(model, horizon, act_dim), episodes


def test_noise_depends_on_sample_id_and_seed_not_batch():
    tau_a, eps_a = draw_noise(["x:1", "x:2", "x:3"], 5, (4, 2), seed=7)
    tau_b, eps_b = draw_noise(["x:3"], 5, (4, 2), seed=7)
    assert torch.equal(tau_a[2], tau_b[0]) and torch.equal(eps_a[2], eps_b[0])
    tau_c, _ = draw_noise(["x:3"], 5, (4, 2), seed=8)
    assert not torch.equal(tau_c[0], tau_b[0])
    assert not torch.equal(tau_a[0], tau_a[1])
    assert ((tau_a >= 0) & (tau_a < 1)).all()
