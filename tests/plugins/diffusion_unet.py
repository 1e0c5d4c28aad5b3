"""A user's own policy plugged into ATHENA curation: a small diffusion policy whose noise
predictor is a Conv1d U-Net over the action chunk (as in Diffusion Policy), FiLM-conditioned on
the proprioceptive observation and the diffusion time. Nothing here comes from athena_ros but
the episode arrays it reads; ``make_adapter`` is the plug-in factory
(``--adapter tests.plugins.diffusion_unet:make_adapter``).

Diffusion in continuous time tau in [0, 1] with the cosine schedule
``abar(tau) = cos(pi tau / 2)^2``: ``x_tau = sqrt(abar) a + sqrt(1 - abar) eps``; the network
predicts eps. Per-sample training loss: mean over the M (tau, eps) draws of
``||eps_hat(x_tau, s, tau) - eps||^2``; test quantity: mean of ``||eps_hat||^2``, the analogue
of the square-flow surrogate of App. A.1.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

WEIGHTS, CONFIG = "unet.pt", "unet.json"


class FiLMBlock(nn.Module):
    """Two 3-tap convolutions, the first's output scaled and shifted by the condition."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv1d(c_in, c_out, 3, padding=1)
        self.conv2 = nn.Conv1d(c_out, c_out, 3, padding=1)
        self.film = nn.Linear(cond_dim, 2 * c_out)
        self.skip = nn.Conv1d(c_in, c_out, 1)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        scale, shift = self.film(cond).unsqueeze(-1).chunk(2, dim=1)
        h = F.mish(self.conv1(x)) * (1 + scale) + shift
        return F.mish(self.conv2(h)) + self.skip(x)


class ConvUNet1d(nn.Module):
    """eps_hat(x (N, H, A), tau (N,), obs (N, D)) -> (N, H, A); one down and one up level."""

    def __init__(self, obs_dim: int, action_dim: int, width: int = 16, cond_dim: int = 32):
        super().__init__()
        self.cond = nn.Sequential(nn.Linear(obs_dim + 8, cond_dim), nn.Mish(),
                                  nn.Linear(cond_dim, cond_dim))
        self.down = FiLMBlock(action_dim, width, cond_dim)
        self.pool = nn.Conv1d(width, 2 * width, 3, stride=2, padding=1)
        self.mid = FiLMBlock(2 * width, 2 * width, cond_dim)
        self.up = FiLMBlock(3 * width, width, cond_dim)
        self.out = nn.Conv1d(width, action_dim, 1)

    def forward(self, x: torch.Tensor, tau: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        freqs = torch.exp(torch.arange(4, dtype=x.dtype) * -math.log(100.0) / 3)
        angles = 100.0 * tau[:, None] * freqs
        c = self.cond(torch.cat([obs, angles.sin(), angles.cos()], dim=1))
        h = self.down(x.transpose(1, 2), c)
        m = self.mid(self.pool(h), c)
        u = F.interpolate(m, size=h.shape[-1], mode="nearest")
        return self.out(self.up(torch.cat([u, h], dim=1), c)).transpose(1, 2)


@dataclass(frozen=True)
class Sample:
    sample_id: str
    obs: np.ndarray  # (28,) qpos + qvel
    actions: np.ndarray  # (H, 14)


def episode_samples(episode: Any, horizon: int) -> list[Sample]:
    obs = np.concatenate([episode.qpos, episode.qvel], axis=1)
    acts = np.concatenate([episode.actions, np.repeat(episode.actions[-1:], horizon, 0)])
    return [Sample(f"{episode.episode_id}:{t}", obs[t], acts[t : t + horizon])
            for t in range(episode.length)]


def _abar(tau: torch.Tensor) -> torch.Tensor:
    return torch.cos(0.5 * math.pi * tau).pow(2).clamp(1e-4, 1.0)


class DiffusionUNetAdapter:
    """The InfluenceAdapter of :class:`ConvUNet1d` (structural, athena_ros.influence.adapter)."""

    def __init__(self, model: ConvUNet1d, config: dict[str, Any]) -> None:
        self.model = model
        self.horizon = int(config["horizon"])
        self.noise_shape = (self.horizon, 14)
        self.stats = {k: torch.tensor(v, dtype=torch.float32) for k, v in config["stats"].items()}

    def episode_samples(self, episode: Any) -> list[Sample]:
        return episode_samples(episode, self.horizon)

    def collate(self, samples: Sequence[Sample]) -> dict[str, torch.Tensor]:
        s = self.stats
        dtype = next(self.model.parameters()).dtype
        obs = torch.from_numpy(np.stack([x.obs for x in samples])).to(dtype)
        act = torch.from_numpy(np.stack([x.actions for x in samples])).to(dtype)
        return {"obs": (obs - s["obs_mean"].to(dtype)) / s["obs_std"].to(dtype),
                "actions": (act - s["act_mean"].to(dtype)) / s["act_std"].to(dtype)}

    def _predict(self, batch, tau, eps):
        b, m = tau.shape
        a = batch["actions"].unsqueeze(1)
        abar = _abar(tau)[..., None, None]
        x = abar.sqrt() * a + (1 - abar).sqrt() * eps
        obs = batch["obs"].repeat_interleave(m, dim=0)  # sample-major: draws of b contiguous
        pred = self.model(x.reshape(b * m, *self.noise_shape), tau.reshape(b * m), obs)
        return pred.reshape(b, m, *self.noise_shape)

    def training_loss(self, batch, tau, eps) -> torch.Tensor:
        return (self._predict(batch, tau, eps) - eps).pow(2).sum((2, 3)).mean(1)

    def test_quantity(self, batch, tau, eps) -> torch.Tensor:
        return self._predict(batch, tau, eps).pow(2).sum((2, 3)).mean(1)


def train(episodes: Sequence[Any], out: Path, horizon: int = 8, steps: int = 60,
          seed: int = 0) -> Path:
    """The user's own training script: fit the U-Net on ``episodes``, save a checkpoint."""
    torch.manual_seed(seed)
    samples = [s for e in episodes for s in episode_samples(e, horizon)]
    obs = np.stack([s.obs for s in samples])
    act = np.concatenate([s.actions for s in samples])
    config = {"horizon": horizon, "width": 16, "stats": {
        "obs_mean": obs.mean(0).tolist(), "obs_std": (obs.std(0) + 1e-3).tolist(),
        "act_mean": act.mean(0).tolist(), "act_std": (act.std(0) + 1e-3).tolist()}}
    model = ConvUNet1d(28, 14, width=config["width"])
    adapter = DiffusionUNetAdapter(model, config)
    opt = torch.optim.Adam(model.parameters(), lr=2e-3)
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        pick = [samples[i] for i in rng.integers(0, len(samples), 32)]
        batch = adapter.collate(pick)
        tau = torch.rand(len(pick), 2)
        eps = torch.randn(len(pick), 2, *adapter.noise_shape)
        loss = adapter.training_loss(batch, tau, eps).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    out.mkdir(parents=True, exist_ok=True)
    torch.save(model.state_dict(), out / WEIGHTS)
    (out / CONFIG).write_text(json.dumps(config))
    return out


def make_adapter(checkpoint: Path, config: Any) -> DiffusionUNetAdapter:
    """The plug-in factory: ``checkpoint`` is the directory :func:`train` wrote; ``config``
    (athena_ros's InfluenceConfig) is not needed by this policy."""
    del config
    cfg = json.loads((Path(checkpoint) / CONFIG).read_text())
    model = ConvUNet1d(28, 14, width=int(cfg["width"]))
    model.load_state_dict(torch.load(Path(checkpoint) / WEIGHTS, weights_only=True))
    model.eval()
    return DiffusionUNetAdapter(model, cfg)
