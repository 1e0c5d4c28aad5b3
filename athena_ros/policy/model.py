"""The action expert: ``v_theta(x_tau, s, tau)``, a residual MLP of ``nn.Linear`` layers.

pi0-style conditioning on (state, task, tau): the noisy chunk is the main input; the
conditioning vector ``c = SiLU(Linear([s, task_emb, time_feat]))`` modulates every block (FiLM).
When the observation spec names cameras, ``s`` is the state joined with the features of an
image encoder (:mod:`athena_ros.policy.encoder`), computed once per sample.
LayerNorms carry no parameters, so all parameters sit in ``nn.Linear`` (and the encoder's
``nn.Conv2d``) layers, the layers the influence featurizer projects. Inputs and outputs are
in normalized units; the normalization statistics are buffers saved with the weights. With
``relative_actions`` the chunk is modelled as joint-space offsets ``a_{t+k} - qpos_t`` from the
current joint positions.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

from athena_ros.policy.config import PolicyConfig
from athena_ros.policy.encoder import build_encoder


def time_features(tau: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal features of tau in [0, 1]: (N,) -> (N, dim), frequencies 1 .. 1000 / (2 pi)."""
    half = dim // 2
    freqs = torch.exp(torch.linspace(0.0, math.log(1000.0), half, device=tau.device))
    angles = tau.to(torch.float32)[:, None] * freqs[None, :]
    return torch.cat([torch.sin(angles), torch.cos(angles)], dim=1)


class FiLMBlock(nn.Module):
    """``h + W2 SiLU(W1 (LN(h) * (1 + scale) + shift))`` with (scale, shift) = Linear(c)."""

    def __init__(self, hidden: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(hidden, elementwise_affine=False)
        self.film = nn.Linear(hidden, 2 * hidden)
        self.fc1 = nn.Linear(hidden, hidden)
        self.fc2 = nn.Linear(hidden, hidden)

    def forward(self, h: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        scale, shift = self.film(c).chunk(2, dim=-1)
        y = self.norm(h) * (1.0 + scale) + shift
        return h + self.fc2(F.silu(self.fc1(y)))


class FlowMatchingPolicy(nn.Module):
    """Velocity field over action chunks, with Euler sampling (App. A.1 convention).

    ``x_tau = tau * eps + (1 - tau) * a``: tau = 0 is the action, tau = 1 the noise; sampling
    integrates ``dx/dtau = v`` from tau = 1 down to 0 in ``sample_steps`` Euler steps.
    """

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        if not config.tasks:
            raise ValueError("PolicyConfig.tasks must name at least one task")
        self.config = config
        c = config
        chunk = c.horizon * c.action_dim
        self.task_embed = nn.Linear(len(c.tasks), c.task_dim, bias=False)
        self.encoder = build_encoder(c) if c.observation.cameras else None
        image_dim = 0 if self.encoder is None else self.encoder.out_features
        self.cond = nn.Linear(c.obs_dim + image_dim + c.task_dim + c.time_dim, c.hidden)
        self.inp = nn.Linear(chunk, c.hidden)
        self.blocks = nn.ModuleList(FiLMBlock(c.hidden) for _ in range(c.blocks))
        self.out_norm = nn.LayerNorm(c.hidden, elementwise_affine=False)
        self.out = nn.Linear(c.hidden, chunk)
        self.register_buffer("obs_mean", torch.zeros(c.obs_dim))
        self.register_buffer("obs_std", torch.ones(c.obs_dim))
        self.register_buffer("act_mean", torch.zeros(c.action_dim))
        self.register_buffer("act_std", torch.ones(c.action_dim))

    # ---- normalization -------------------------------------------------------------------
    def set_normalization(
        self,
        obs_mean: torch.Tensor,
        obs_std: torch.Tensor,
        act_mean: torch.Tensor,
        act_std: torch.Tensor,
    ) -> None:
        """Store statistics (std floored at ``config.std_floor``)."""
        floor = self.config.std_floor
        self.obs_mean.copy_(obs_mean)
        self.obs_std.copy_(obs_std.clamp_min(floor))
        self.act_mean.copy_(act_mean)
        self.act_std.copy_(act_std.clamp_min(floor))

    def normalize_obs(self, obs: torch.Tensor) -> torch.Tensor:
        return (obs - self.obs_mean) / self.obs_std

    def normalize_actions(self, actions: torch.Tensor) -> torch.Tensor:
        return (actions - self.act_mean) / self.act_std

    def denormalize_actions(self, actions: torch.Tensor) -> torch.Tensor:
        return actions * self.act_std + self.act_mean

    def relative(self, chunks: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """Raw chunks (B, H, A) -> the modelled quantity: minus ``qpos_t`` when relative."""
        if not self.config.relative_actions:
            return chunks
        return chunks - obs[:, None, : self.config.action_dim]

    def absolute(self, chunks: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """Inverse of :meth:`relative`."""
        if not self.config.relative_actions:
            return chunks
        return chunks + obs[:, None, : self.config.action_dim]

    def task_onehot(self, tasks: list[str]) -> torch.Tensor:
        """(B, n_tasks) one-hot rows; raises for a task outside the vocabulary."""
        index = {t: i for i, t in enumerate(self.config.tasks)}
        try:
            ids = torch.tensor([index[t] for t in tasks], dtype=torch.long)
        except KeyError as exc:
            raise ValueError(
                f"task {exc.args[0]!r} not in the policy's tasks {list(self.config.tasks)}"
            ) from None
        return F.one_hot(ids, len(self.config.tasks)).to(self.obs_mean.dtype)

    # ---- velocity field ------------------------------------------------------------------
    def features(self, obs: torch.Tensor, images: torch.Tensor | None = None) -> torch.Tensor:
        """(B, D [+ F]): normalized ``obs`` joined with the encoder's features of ``images``
        (B, n_cam, 3, H, W) uint8; ``obs`` itself for a policy without cameras."""
        if self.encoder is None:
            return obs
        if images is None:
            raise ValueError(f"the policy observes cameras {self.config.observation.cameras}; "
                             "no images were given")
        return torch.cat([obs, self.encoder(images.to(obs.dtype) / 255.0)], dim=-1)

    def forward(
        self, x: torch.Tensor, obs: torch.Tensor, task: torch.Tensor, tau: torch.Tensor
    ) -> torch.Tensor:
        """Velocity (N, H, A) of noisy chunks ``x`` (N, H, A) given the observation features
        ``obs`` (N, D [+ F], :meth:`features` of the normalized state), one-hot ``task``
        (N, K) and ``tau`` (N,). All normalized units."""
        n = x.shape[0]
        cond = torch.cat(
            [obs, self.task_embed(task), time_features(tau, self.config.time_dim)], dim=-1
        )
        c = F.silu(self.cond(cond))
        h = self.inp(x.reshape(n, -1))
        for block in self.blocks:
            h = block(h, c)
        return self.out(self.out_norm(h)).reshape(x.shape)

    @torch.no_grad()
    def sample(
        self,
        obs: torch.Tensor,
        task: torch.Tensor,
        generator: torch.Generator | None = None,
        steps: int | None = None,
        noise: torch.Tensor | None = None,
        images: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Action chunks (B, H, A) in physical units for raw ``obs`` (B, D), one-hot ``task``
        and, for a policy with cameras, ``images`` (B, n_cam, 3, H, W) uint8.

        The Euler integration starts from ``noise`` (B, H, A) when given, else from a draw of
        ``generator``.
        """
        steps = steps or self.config.sample_steps
        b = obs.shape[0]
        shape = (b, self.config.horizon, self.config.action_dim)
        if noise is None:
            x = torch.randn(shape, generator=generator, dtype=obs.dtype)
        else:
            if tuple(noise.shape) != shape:
                raise ValueError(f"noise must have shape {shape}, got {tuple(noise.shape)}")
            x = noise.to(obs.dtype)
        s = self.features(self.normalize_obs(obs), images)
        dt = 1.0 / steps
        for k in range(steps):
            tau = torch.full((b,), 1.0 - k * dt, dtype=obs.dtype)
            x = x - dt * self(x, s, task, tau)
        return self.absolute(self.denormalize_actions(x), obs)


def linear_fraction(model: nn.Module) -> float:
    """Fraction of trainable parameters inside ``nn.Linear`` / ``nn.Conv1d`` / ``nn.Conv2d``."""
    total = sum(p.numel() for p in model.parameters())
    layers = (nn.Linear, nn.Conv1d, nn.Conv2d)
    linear = sum(
        p.numel() for m in model.modules() if isinstance(m, layers) for p in m.parameters()
    )
    return linear / total
