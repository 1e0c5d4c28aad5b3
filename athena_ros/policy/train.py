"""Training the policy on demonstration episodes: seeded, resumable, with a progress bar.

Objective: ``flow_matching_loss`` (App. A.1) with one (tau, eps) draw per sample, averaged over
the batch and divided by ``H * A`` (a constant, so the gradient clip is per element). A
training set with sample weights (a ``weights`` curation, :class:`~athena_ros.policy.data.
KeptFrames`) takes the weighted mean ``sum_b w_b L_b / sum_b w_b`` over the batch instead
(:func:`batch_loss`); the batch is still drawn uniformly from the samples, those of weight 0
being absent from the set. With
``TrainConfig.ema`` > 0 the checkpoint's weights are an exponential moving average of the
trained ones (decay ``min(ema, (1 + k) / (10 + k))`` at step k); the trained weights travel in
``train_state.pt`` so a resumed run continues both.
"""

from __future__ import annotations

import copy
import fnmatch
import logging
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch

from athena_ros import progress as P
from athena_ros.episodes import Episode
from athena_ros.policy.checkpoint import (
    lineage_of,
    load_train_state,
    load_weights,
    read_policy_config,
    save_checkpoint,
)
from athena_ros.policy.config import PolicyConfig, TrainConfig
from athena_ros.policy.data import KeptFrames, TrainingSet
from athena_ros.policy.flow import flow_matching_loss
from athena_ros.policy.history import keep_history
from athena_ros.policy.model import FlowMatchingPolicy

log = logging.getLogger(__name__)


def learning_rate(step: int, cfg: TrainConfig) -> float:
    """Linear warm-up to ``cfg.lr``, then cosine decay to ``cfg.lr * cfg.min_lr_ratio``."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    span = max(1, cfg.steps - cfg.warmup_steps)
    progress = min(1.0, (step - cfg.warmup_steps) / span)
    floor = cfg.lr * cfg.min_lr_ratio
    return floor + (cfg.lr - floor) * 0.5 * (1.0 + math.cos(math.pi * progress))


@torch.no_grad()
def update_ema(average: torch.nn.Module, model: torch.nn.Module, decay: float, step: int) -> None:
    """``average <- d * average + (1 - d) * model`` with ``d = min(decay, (1+step)/(10+step))``."""
    d = min(decay, (1.0 + step) / (10.0 + step))
    for pa, pm in zip(average.parameters(), model.parameters(), strict=True):
        pa.lerp_(pm, 1.0 - d)


def batch_loss(per_sample: torch.Tensor, weights: torch.Tensor | None) -> torch.Tensor:
    """The batch's loss: the mean of the per-sample losses (B,), or with ``weights`` (B,)
    their weighted mean (self-normalized, so a batch's scale does not follow its weights)."""
    if weights is None:
        return per_sample.mean()
    return (weights * per_sample).sum() / weights.sum()


ARM_DIMS = [*range(0, 6), *range(7, 13)]  # ALOHA order: left arm, left gripper, right arm, ...


def noisy_batch(
    model: FlowMatchingPolicy,
    data: TrainingSet,
    full: dict[str, torch.Tensor],
    idx: torch.Tensor,
    std: float,
    generator: torch.Generator,
) -> dict[str, torch.Tensor]:
    """Samples ``idx`` with N(0, std^2) added to the observed arm joint positions; the
    absolute target chunk is unchanged, so a relative label points back to the demo."""
    obs = data.obs[idx].clone()
    obs[:, ARM_DIMS] += std * torch.randn(len(idx), len(ARM_DIMS), generator=generator)
    batch = {
        "obs": model.normalize_obs(obs),
        "task": full["task"][idx],
        "actions": model.normalize_actions(model.relative(data.actions[idx], obs)),
    }
    if "images" in full:
        batch["images"] = full["images"][idx]
    return batch


@dataclass
class _Run:
    """What one training run changes: the model, its average, the optimizer, the generator,
    and where it started (a resumed run: its step and the time spent before)."""

    out: Path
    model: FlowMatchingPolicy
    average: FlowMatchingPolicy | None
    optimizer: torch.optim.Optimizer
    generator: torch.Generator
    start: int = 0
    prior_seconds: float = 0.0
    prior_cpu: float = 0.0

    def resume(self, resume: bool, steps: int) -> None:
        """Continue from ``train_state.pt`` when asked and present; never overwrite another
        run's checkpoint."""
        state = load_train_state(self.out) if resume else None
        if state is None and (self.out / "weights.pt").exists():
            raise FileExistsError(
                f"{self.out} already holds a checkpoint; resume it or choose another")
        if state is None:
            return
        load_weights(self.average or self.model, self.out / "weights.pt")
        if self.average is not None:
            self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["generator"])
        self.start = int(state["step"])
        self.prior_seconds = float(state["train_seconds"])
        self.prior_cpu = float(state.get("train_cpu_seconds", 0.0))
        log.info("resuming %s at step %d of %d", self.out, self.start, steps)

    def save(self, meta: dict, step: int, loss: float, t0: float, c0: float) -> None:
        seconds = self.prior_seconds + time.monotonic() - t0
        cpu = self.prior_cpu + time.process_time() - c0  # this process's CPU time (all threads)
        train_state = {
            "optimizer": self.optimizer.state_dict(),
            "generator": self.generator.get_state(),
            "step": step,
            "train_seconds": seconds,
            "train_cpu_seconds": cpu,
        }
        if self.average is not None:
            train_state["model"] = self.model.state_dict()
        save_checkpoint(
            self.out,
            self.average or self.model,
            {**meta, "step": step, "loss_ema": loss, "train_seconds": seconds,
             "train_cpu_seconds": cpu},
            train_state,
        )

    def step(self, data: TrainingSet, full: dict[str, torch.Tensor], cfg: TrainConfig,
             step: int) -> float:
        """One optimizer step on a batch drawn from ``generator``; the batch loss."""
        model, generator = self.model, self.generator
        h, a = model.config.horizon, model.config.action_dim
        for group in self.optimizer.param_groups:
            group["lr"] = learning_rate(step, cfg)
        idx = torch.randint(len(data), (cfg.batch_size,), generator=generator)
        if cfg.state_noise > 0:
            batch = noisy_batch(model, data, full, idx, cfg.state_noise, generator)
        else:
            batch = {k: v[idx] for k, v in full.items()}
        tau = torch.rand(cfg.batch_size, 1, generator=generator)
        eps = torch.randn(cfg.batch_size, 1, h, a, generator=generator)
        weights = None if data.weights is None else data.weights[idx]
        loss = batch_loss(flow_matching_loss(model, batch, tau, eps), weights) / (h * a)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        self.optimizer.step()
        if self.average is not None:
            update_ema(self.average, model, cfg.ema, step)
        return loss.detach().item()


def _start(episodes: Sequence[Episode], policy_cfg: PolicyConfig, init: Path | None,
           seed: int, kept: Mapping[str, KeptFrames] | None = None
           ) -> tuple[FlowMatchingPolicy, TrainingSet]:
    """The model training starts from and its data: random weights (seed ``seed``) with the
    data's normalization, or exactly the weights of checkpoint ``init`` (its architecture,
    task vocabulary, observation spec and normalization; ``policy_cfg`` is not used)."""
    if init is not None:
        policy_cfg = read_policy_config(init)
        if missing := sorted({e.task for e in episodes} - set(policy_cfg.tasks)):
            raise ValueError(f"tasks {missing} are not in the vocabulary of {init} "
                             f"({list(policy_cfg.tasks)}); fine-tune from a base that names "
                             "them or train from scratch")
    elif not policy_cfg.tasks:
        policy_cfg = PolicyConfig(
            **{**policy_cfg.to_dict(), "tasks": sorted({e.task for e in episodes})}
        )
    data = TrainingSet.from_episodes(episodes, policy_cfg.horizon, policy_cfg.observation, kept)
    torch.manual_seed(seed)
    model = FlowMatchingPolicy(policy_cfg)
    if init is None:
        model.set_normalization(*data.statistics(model))
    else:
        load_weights(model, Path(init) / "weights.pt")
    return model, data


def trainable_parameters(model: torch.nn.Module, patterns: Sequence[str]) -> list:
    """The parameters whose names match one of ``patterns`` (all when empty); the others
    are frozen (``requires_grad`` False, so backward stops before them)."""
    if not patterns:
        return list(model.parameters())
    chosen = []
    for name, param in model.named_parameters():
        param.requires_grad_(any(fnmatch.fnmatchcase(name, p) for p in patterns))
        if param.requires_grad:
            chosen.append(param)
    if not chosen:
        names = [n for n, _ in model.named_parameters()]
        raise ValueError(f"trainable {list(patterns)} matches no parameter of {names[:4]}...")
    return chosen


def train_policy(
    episodes: Sequence[Episode],
    out: Path | str,
    policy_cfg: PolicyConfig,
    train_cfg: TrainConfig,
    resume: bool = False,
    progress: bool = True,
    init: Path | str | None = None,
    meta: dict | None = None,
    kept: Mapping[str, KeptFrames] | None = None,
) -> FlowMatchingPolicy:
    """Train on ``episodes`` and write the checkpoint directory ``out``.

    With ``resume`` and a ``train_state.pt`` in ``out``, training continues from its step with
    the saved optimizer and random-generator state: the result equals an uninterrupted run.
    The policy's task vocabulary is ``policy_cfg.tasks`` or, when empty, the episodes' tasks.
    With ``init`` (a checkpoint directory, e.g. a base of :mod:`athena_ros.policy.base`) the
    policy starts from exactly its weights with a fresh optimizer (fine-tuning); the
    checkpoint's ``lineage`` names the base and counts the steps from it. ``meta`` joins the
    checkpoint's config.json. ``kept``: episode id -> the frames of it to train on and their
    weights (a curation inside demonstrations, :mod:`athena_ros.policy.data`); the others
    train whole.
    """
    out = Path(out)
    init = None if init is None else Path(init)
    torch.set_num_threads(train_cfg.threads)
    model, data = _start(episodes, policy_cfg, init, train_cfg.seed, kept)
    policy_cfg = model.config
    lineage = lineage_of(init)
    optimizer = torch.optim.Adam(
        trainable_parameters(model, train_cfg.trainable), lr=train_cfg.lr,
        weight_decay=train_cfg.weight_decay
    )
    generator = torch.Generator().manual_seed(train_cfg.seed)
    run = _Run(out, model, copy.deepcopy(model) if train_cfg.ema > 0 else None, optimizer,
               generator)
    run.resume(resume, train_cfg.steps)
    full = data.normalized(model)
    meta = {
        **(meta or {}),
        "train": train_cfg.to_dict(),
        "episodes": [e.episode_id for e in episodes],
        "datasets": sorted({str(e.path.parent) for e in episodes}),
        "num_samples": len(data),
        "trimmed_episodes": sorted(set(kept or {}) & {e.episode_id for e in episodes}),
        "weighted": data.weights is not None,
        "num_parameters": sum(p.numel() for p in model.parameters()),
    }
    log.info(
        "training on %d samples from %d episodes, %d parameters, observing %s, from %s",
        len(data),
        len(episodes),
        meta["num_parameters"],
        policy_cfg.observation.describe(),
        "scratch" if init is None else init,
    )
    model.train()
    t0, c0 = time.monotonic(), time.process_time()
    ema = float("nan")
    bar = P.bar(
        range(run.start, train_cfg.steps),
        initial=run.start,
        total=train_cfg.steps,
        desc="train",
        disable=not progress,
    )
    for step in bar:
        value = run.step(data, full, train_cfg, step)
        ema = value if math.isnan(ema) else 0.98 * ema + 0.02 * value
        bar.set_postfix(loss=f"{ema:.4f}", refresh=False)
        done = step + 1
        if done % train_cfg.checkpoint_every == 0 or done == train_cfg.steps:
            run.save({**meta, "lineage": lineage(done)}, done, ema, t0, c0)
            if train_cfg.keep_checkpoints > 1:
                keep_history(out, done, train_cfg.keep_checkpoints)
    bar.close()
    if train_cfg.steps == 0 and run.start == 0:  # zero steps: the start point, with lineage
        run.save({**meta, "lineage": lineage(0)}, 0, ema, t0, c0)
    elif run.start >= train_cfg.steps:
        log.info("%s already trained for %d steps", out, run.start)
    return (run.average or model).eval()
