"""A user's own ACT-style policy plugged into ATHENA curation (the worked example of the README's
"Bring your own policy"): plain torch, ``nn.TransformerEncoder`` over observation tokens,
``nn.TransformerDecoder`` with 20 learned queries (an ``nn.Embedding``), an L1 loss on 20-step
action chunks and no noise draws (``noise_shape = ()``), about 170k parameters. Nothing here
comes from athena_ros but the public ``Episode`` arrays it reads (``qpos``, ``qvel``,
``actions``, ``episode_id``, ``length``).

* ``train(episodes, out)`` is the user's own training script; ``make_adapter`` the plug-in
  factory (``--adapter tests.plugins.act_policy:make_adapter``); ``act`` runs the policy in
  the simulator or on the robot (``eval --adapter``, the ``policy_runner`` node's
  ``adapter``).
* Training loss (the demos' features): the chunk's L1 error ``mean |a_hat(s) - a|``, ACT's
  loss without its VAE term. Test quantity (``square_flow``): ``||a_hat(s)||^2``, the
  squared norm of the output as the paper's f_sf is of the velocity (App. A.1); with the
  shipped ``rollout_loss`` the rollouts' L1 error on the chunks they executed.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

WEIGHTS, CONFIG = "act.pt", "act.json"
CHUNK, QUERIES, ARM = 20, 20, 14


class ACTPolicy(nn.Module):
    """a_hat(s): two observation tokens (joint positions, velocities) -> encoder -> 20 queries
    attend to it in the decoder -> a (20, 14) chunk."""

    def __init__(self, width: int = 64, heads: int = 4, ff: int = 256, enc_layers: int = 2,
                 dec_layers: int = 1, dropout: float = 0.1, pose: bool = False) -> None:
        super().__init__()
        self.qpos_in = nn.Linear(ARM, width)
        self.qvel_in = nn.Linear(ARM, width)
        self.pose_in = nn.Linear(7, width) if pose else None  # the simulator's object pose
        self.obs_pos = nn.Embedding(2 + pose, width)
        self.encoder = nn.TransformerEncoder(
            nn.TransformerEncoderLayer(width, heads, ff, dropout, batch_first=True),
            enc_layers, enable_nested_tensor=False)
        self.decoder = nn.TransformerDecoder(
            nn.TransformerDecoderLayer(width, heads, ff, dropout, batch_first=True), dec_layers)
        self.queries = nn.Embedding(QUERIES, width)
        self.head = nn.Linear(width, ARM)

    def forward(self, qpos: torch.Tensor, qvel: torch.Tensor,
                pose: torch.Tensor | None = None) -> torch.Tensor:
        n = qpos.shape[0]
        parts = [self.qpos_in(qpos), self.qvel_in(qvel)]
        if self.pose_in is not None:
            parts.append(self.pose_in(pose))
        ids = torch.arange(len(parts), device=qpos.device)
        tokens = torch.stack(parts, dim=1) + self.obs_pos(ids)
        memory = self.encoder(tokens)
        q = self.queries(torch.arange(QUERIES, device=qpos.device)).expand(n, -1, -1)
        return self.head(self.decoder(q, memory))  # (N, 20, 14)


@dataclass(frozen=True)
class Sample:
    sample_id: str
    qpos: np.ndarray  # (14,)
    qvel: np.ndarray  # (14,)
    chunk: np.ndarray  # (20, 14) the next 20 actions, the last repeated past the end
    pose: np.ndarray  # (7,) the object pose (zeros when the episode has none)


def episode_samples(episode: Any) -> list[Sample]:
    """One sample per step of an ``Episode`` (athena_ros.episodes)."""
    acts = np.concatenate([episode.actions, np.repeat(episode.actions[-1:], CHUNK, 0)])
    pose = getattr(episode, "object_pose", None)
    pose = np.zeros((episode.length, 7)) if pose is None else pose
    return [Sample(f"{episode.episode_id}:{t}", episode.qpos[t], episode.qvel[t],
                   acts[t:t + CHUNK], pose[t]) for t in range(episode.length)]


class ACTAdapter:
    """The InfluenceAdapter of :class:`ACTPolicy` (structural, athena_ros.influence.adapter),
    with ``act`` for rollouts."""

    noise_shape: tuple[int, ...] = ()  # deterministic: no (tau, eps) draws
    execute = 10  # rows of each chunk run before re-planning

    def __init__(self, model: ACTPolicy, config: dict[str, Any]) -> None:
        self.model = model
        self.object_pose = model.pose_in is not None  # act is then given the object pose
        self.stats = {k: torch.tensor(v, dtype=torch.float32) for k, v in config["stats"].items()}

    def episode_samples(self, episode: Any) -> list[Sample]:
        return episode_samples(episode)

    def _norm(self, key: str, x: torch.Tensor) -> torch.Tensor:
        return (x - self.stats[f"{key}_mean"].to(x.dtype)) / self.stats[f"{key}_std"].to(x.dtype)

    def collate(self, samples: Sequence[Sample]) -> dict[str, torch.Tensor]:
        dtype = next(self.model.parameters()).dtype
        stack = {k: torch.from_numpy(np.stack([getattr(s, k) for s in samples])).to(dtype)
                 for k in ("qpos", "qvel", "chunk", "pose")}
        return {"qpos": self._norm("qpos", stack["qpos"]),
                "qvel": self._norm("qvel", stack["qvel"]),
                "chunk": self._norm("act", stack["chunk"]), "pose": stack["pose"]}

    def _predict(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.model(batch["qpos"], batch["qvel"], batch["pose"])

    def training_loss(self, batch: dict[str, torch.Tensor], tau: torch.Tensor,
                      eps: torch.Tensor) -> torch.Tensor:
        """Per-sample L1 chunk loss (tau, eps: (B, 0), unused)."""
        pred = self._predict(batch)
        return (pred - batch["chunk"]).abs().mean((1, 2))

    def test_quantity(self, batch: dict[str, torch.Tensor], tau: torch.Tensor,
                      eps: torch.Tensor) -> torch.Tensor:
        """Per-sample squared norm of the predicted chunk (the square-flow analogue)."""
        return self._predict(batch).pow(2).mean((1, 2))

    def act(self, observation: dict[str, Any]) -> np.ndarray:
        """The (20, 14) chunk of joint targets for ``{"qpos": (14,), "qvel": (14,), ...}``."""
        self.model.eval()
        dtype = next(self.model.parameters()).dtype
        qpos = torch.as_tensor(np.asarray(observation["qpos"])[None], dtype=dtype)
        qvel = torch.as_tensor(np.asarray(observation["qvel"])[None], dtype=dtype)
        pose = torch.as_tensor(np.asarray(observation.get("object_pose", np.zeros(7)))[None],
                               dtype=dtype)
        with torch.no_grad():
            pred = self.model(self._norm("qpos", qpos), self._norm("qvel", qvel), pose)[0]
        s = self.stats
        return (pred * s["act_std"].to(dtype) + s["act_mean"].to(dtype)).double().numpy()


def train(episodes: Sequence[Any], out: Path, steps: int = 60, seed: int = 0,
          batch_size: int = 32, **arch: int) -> Path:
    """The user's own training script: fit the policy on ``episodes`` (L1 on the chunks, ACT
    style), save ``act.pt`` (a state dict) and ``act.json`` (normalization, architecture)."""
    torch.manual_seed(seed)
    samples = [s for e in episodes for s in episode_samples(e)]

    def stats(x: np.ndarray) -> tuple[list[float], list[float]]:
        return x.mean(0).tolist(), (x.std(0) + 1e-3).tolist()

    (qm, qs), (vm, vs) = (stats(np.stack([getattr(s, k) for s in samples]))
                          for k in ("qpos", "qvel"))
    am, as_ = stats(np.concatenate([s.chunk for s in samples]))
    config = {"arch": arch, "stats": {"qpos_mean": qm, "qpos_std": qs, "qvel_mean": vm,
                                      "qvel_std": vs, "act_mean": am, "act_std": as_}}
    model = ACTPolicy(**arch)
    adapter = ACTAdapter(model, config)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=1e-4)
    rng = np.random.default_rng(seed)
    empty = torch.zeros(batch_size, 0)
    model.train()
    for _ in range(steps):
        batch = adapter.collate([samples[i] for i in rng.integers(0, len(samples), batch_size)])
        loss = adapter.training_loss(batch, empty, empty).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    out.mkdir(parents=True, exist_ok=True)
    torch.save(model.state_dict(), out / WEIGHTS)
    (out / CONFIG).write_text(json.dumps(config))
    return out


def make_adapter(checkpoint: Path, config: Any) -> ACTAdapter:
    """The plug-in factory: ``checkpoint`` is the directory :func:`train` wrote; ``config``
    (athena_ros's InfluenceConfig) is not needed by this policy."""
    del config
    cfg = json.loads((Path(checkpoint) / CONFIG).read_text())
    model = ACTPolicy(**cfg.get("arch", {}))
    model.load_state_dict(torch.load(Path(checkpoint) / WEIGHTS, weights_only=True))
    model.eval()
    return ACTAdapter(model, cfg)


def fit(retained: dict[str, Any], out: Path) -> Path:
    """The trainer the loop and the finetuner hand the retained list to
    (``--trainer tests.plugins.act_policy:fit``, athena_ros.policy.external): train on the
    ``kept`` demos of ``dataset_dir``, read with athena_ros's public reader."""
    from athena_ros.episodes import load_episodes

    demos, _ = load_episodes(retained["dataset_dir"], retained["kept"], kind="demo")
    return train(demos, Path(out), steps=int(retained.get("steps", 40) or 40))


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m tests.plugins.act_policy BAGS OUT [--steps N]``: train on the demos of a
    dataset (read with athena_ros's public reader), as a user's script would."""
    import argparse

    from athena_ros.episodes import load_episodes

    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("bags", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--mapping", default=None, help="topic mapping of foreign bags")
    args = parser.parse_args(argv)
    kw = {}
    if args.mapping:
        from athena_ros.episodes.mapping import load_mapping

        kw["mapping"] = load_mapping(args.mapping)
    demos, bad = load_episodes(args.bags, kind="demo", **kw)
    print(f"training on {len(demos)} demos ({len(bad)} unreadable)")
    train(demos, args.out, steps=args.steps)
    print(f"checkpoint: {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
