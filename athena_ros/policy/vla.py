"""A VLA-sized action expert for benchmarking the influence engine at scale.

pi0-style flow-matching transformer: the H actions of the noisy chunk are tokens, preceded by
``prefix`` conditioning tokens (a stand-in for a VLM's prefix features, here a Linear of the
state); the (state, task, tau) vector modulates every block (adaLN: scale and shift of the
norms). Blocks are pre-norm self-attention (q, k, v, o projections) and a SwiGLU MLP (gate, up,
down). Every parameter sits in an ``nn.Linear`` (norms carry none, positions are sinusoidal
buffers), attention stays inside a sample, so the Kronecker featurizer (Eq. 5) covers the whole
model. The ``vla`` preset has ~120M parameters; ``blocks.*`` holds 64 layers, so k_in = k_out =
16 gives P = 16384. ``forward(x, obs, task, tau)`` has the signature of ``FlowMatchingPolicy``,
so the objectives of ``athena_ros.policy.flow`` apply unchanged.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from athena_ros.policy.model import time_features


@dataclass(frozen=True)
class VLAConfig:
    """Shape of the transformer action expert."""

    obs_dim: int = 35  # state observation
    action_dim: int = 14  # ALOHA joint-position targets
    horizon: int = 16  # H: action tokens per chunk
    tasks: int = 4  # size of the one-hot task vocabulary
    width: int = 1024  # token width
    depth: int = 8  # transformer blocks
    heads: int = 16  # attention heads
    mlp: int = 2816  # SwiGLU hidden width
    prefix: int = 4  # conditioning tokens
    time_dim: int = 256  # sinusoidal features of tau


VLA_PRESETS: dict[str, VLAConfig] = {
    "vla": VLAConfig(),
    "vla-small": VLAConfig(width=256, depth=4, heads=4, mlp=704, time_dim=64),
    "vla-tiny": VLAConfig(width=32, depth=2, heads=4, mlp=64, prefix=2, time_dim=16),
}


def _positions(n: int, dim: int) -> torch.Tensor:
    """(n, dim) fixed sinusoidal position features."""
    pos = torch.arange(n, dtype=torch.float32)[:, None]
    freqs = torch.exp(-math.log(10000.0) * torch.arange(0, dim, 2, dtype=torch.float32) / dim)
    out = torch.zeros(n, dim)
    out[:, 0::2], out[:, 1::2] = torch.sin(pos * freqs), torch.cos(pos * freqs)
    return out


class Block(nn.Module):
    """``h + o(attn(adaLN(h)))``, then ``h + down(silu(gate(y)) * up(y))`` with y = adaLN(h)."""

    def __init__(self, c: VLAConfig) -> None:
        super().__init__()
        self.heads = c.heads
        self.norm = nn.LayerNorm(c.width, elementwise_affine=False)
        self.film = nn.Linear(c.width, 4 * c.width)  # (scale, shift) of both norms
        self.q, self.k, self.v, self.o = (nn.Linear(c.width, c.width) for _ in range(4))
        self.gate = nn.Linear(c.width, c.mlp, bias=False)
        self.up = nn.Linear(c.width, c.mlp, bias=False)
        self.down = nn.Linear(c.mlp, c.width)

    def forward(self, h: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        n, t, w = h.shape
        s1, b1, s2, b2 = self.film(cond)[:, None].chunk(4, dim=-1)
        y = self.norm(h) * (1 + s1) + b1

        def split(z: torch.Tensor) -> torch.Tensor:
            return z.reshape(n, t, self.heads, w // self.heads).transpose(1, 2)

        att = F.scaled_dot_product_attention(split(self.q(y)), split(self.k(y)), split(self.v(y)))
        h = h + self.o(att.transpose(1, 2).reshape(n, t, w))
        y = self.norm(h) * (1 + s2) + b2
        return h + self.down(F.silu(self.gate(y)) * self.up(y))


class VLAActionExpert(nn.Module):
    """Velocity field ``v(x_tau, s, task, tau)`` over action chunks, as a transformer."""

    def __init__(self, config: VLAConfig) -> None:
        super().__init__()
        if config.width % config.heads:
            raise ValueError(f"width {config.width} is not a multiple of heads {config.heads}")
        self.config = c = config
        self.cond = nn.Linear(c.obs_dim + c.tasks + c.time_dim, c.width)
        self.prefix = nn.Linear(c.obs_dim, c.prefix * c.width)
        self.act_in = nn.Linear(c.action_dim, c.width)
        self.blocks = nn.ModuleList(Block(c) for _ in range(c.depth))
        self.out_norm = nn.LayerNorm(c.width, elementwise_affine=False)
        self.out = nn.Linear(c.width, c.action_dim)
        self.register_buffer("pos", _positions(c.prefix + c.horizon, c.width), persistent=False)

    def forward(
        self, x: torch.Tensor, obs: torch.Tensor, task: torch.Tensor, tau: torch.Tensor
    ) -> torch.Tensor:
        """Velocity (N, H, A) of chunks ``x`` (N, H, A) given ``obs`` (N, D), one-hot ``task``
        (N, K) and ``tau`` (N,)."""
        c, n = self.config, x.shape[0]
        cond = F.silu(self.cond(torch.cat([obs, task, time_features(tau, c.time_dim)], -1)))
        prefix = self.prefix(obs).reshape(n, c.prefix, c.width)
        h = torch.cat([prefix, self.act_in(x)], dim=1) + self.pos
        for block in self.blocks:
            h = block(h, cond)
        return self.out(self.out_norm(h[:, c.prefix:]))


@dataclass(frozen=True)
class ChunkSample:
    """A (state, task, action chunk) sample in normalized units."""

    sample_id: str
    obs: torch.Tensor  # (D,)
    task: int
    actions: torch.Tensor  # (H, A)


def synthetic_samples(config: VLAConfig, count: int, seed: int = 0,
                      prefix: str = "vla") -> list[ChunkSample]:
    """``count`` random samples (ids ``f"{prefix}:{i}"``) for benchmarks."""
    g = torch.Generator().manual_seed(seed)
    return [ChunkSample(f"{prefix}:{i}", torch.randn(config.obs_dim, generator=g),
                        i % config.tasks, torch.randn(config.horizon, config.action_dim,
                                                      generator=g)) for i in range(count)]


class VLAAdapter:
    """``InfluenceAdapter`` of the action expert: flow-matching loss and square flow (App. A.1)
    of ``athena_ros.policy.flow``; episodes are sequences of ``ChunkSample``."""

    def __init__(self, model: VLAActionExpert) -> None:
        self.model = model
        self.noise_shape = (model.config.horizon, model.config.action_dim)

    def episode_samples(self, episode: Sequence[ChunkSample]) -> list[ChunkSample]:
        return list(episode)

    def collate(self, samples: Sequence[ChunkSample]) -> dict[str, torch.Tensor]:
        task = torch.tensor([s.task for s in samples])
        return {"obs": torch.stack([s.obs for s in samples]),
                "task": F.one_hot(task, self.model.config.tasks).float(),
                "actions": torch.stack([s.actions for s in samples])}

    def training_loss(self, batch, tau, eps) -> torch.Tensor:
        from athena_ros.policy.flow import flow_matching_loss

        return flow_matching_loss(self.model, batch, tau, eps)

    def test_quantity(self, batch, tau, eps) -> torch.Tensor:
        from athena_ros.policy.flow import square_flow

        return square_flow(self.model, batch, tau, eps)
