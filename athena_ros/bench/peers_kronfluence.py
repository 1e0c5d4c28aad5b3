"""Kronfluence (PyPI ``kronfluence``, the optional ``peers`` extra) on our policy, loss and draws.

The peer a user would pick for influence functions on a torch model (Grosse et al. 2023,
EK-FAC). :class:`FlowTask` is its ``Task`` for our :class:`FlowMatchingPolicy`: the training
loss is the one the policy is trained with (``policy.flow``, Eq. app_flow_loss) with each
sample's M (tau, eps) draws fixed exactly as ATHENA's featurizer draws them
(``influence.adapter.draw_noise``, keyed by the sample id), and the measurement of a rollout
is that loss summed over the rollout's samples (the ``rollout_loss`` test quantity, CUPID's
loss on the actions taken).

Kronfluence takes a tracked layer's leading dimension as the example and sums its outer
products over the others (tokens). Our policy runs the B * M draws as rows, which it would
read as B * M examples, so :func:`sample_losses` runs the same modules on (B, tokens, ...)
inputs: a training example's tokens are its M draws, a rollout's are all its samples' draws
(rollouts padded to one length and masked, so a padded token has a zero output gradient).

Factors are fitted with the empirical Fisher (the demos' own labels), the same second moment
of the per-sample gradients that ATHENA's RTA approximates; the score damping is
Kronfluence's heuristic, 0.1 x the mean eigenvalue (ATHENA's ``damping_scale: 0.1``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.nn import functional as F

from athena_ros.influence.adapter import draw_noise
from athena_ros.policy.model import FlowMatchingPolicy, time_features

STRATEGIES = ("ekfac", "kfac", "diagonal", "identity")
INSTALL = ("pip install '.[peers]' && pip install --no-deps kronfluence==1.0.1 (or `make "
           "peers`; --no-deps because kronfluence's torchvision requirement would replace the "
           "CPU torch 2.13 with torch 2.14 and its CUDA wheels)")


def require_kronfluence() -> Any:
    """The ``kronfluence`` module, or a RuntimeError that says how to install the extra."""
    try:
        import kronfluence
    except ImportError as exc:
        raise RuntimeError(f"the Kronfluence leg needs the optional 'peers' extra ({exc}); "
                           f"install it with: {INSTALL}") from None
    return kronfluence


def _velocity(model: FlowMatchingPolicy, x: torch.Tensor, obs: torch.Tensor,
              task: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
    """``FlowMatchingPolicy.forward`` on (B, L, ...) tokens: x (B, L, H*A), obs (B, L, D),
    task (B, L, K), tau (B, L) -> v (B, L, H*A); the same modules, called as modules."""
    b, n = tau.shape
    tf = time_features(tau.reshape(-1), model.config.time_dim).reshape(b, n, -1)
    c = F.silu(model.cond(torch.cat([obs, model.task_embed(task), tf], dim=-1)))
    h = model.inp(x)
    for block in model.blocks:
        h = block(h, c)
    return model.out(model.out_norm(h))


def sample_losses(model: FlowMatchingPolicy, batch: dict[str, torch.Tensor]) -> torch.Tensor:
    """Per-sample flow-matching loss, shape ``lead`` (the batch's leading dims, (B,) or (R, T)):
    the mean over the M draws of ``||v(x_tau, s, tau) - (eps - a)||^2`` (``policy.flow``).

    ``obs`` (*lead, D) normalized, ``task`` (*lead, K), ``actions`` (*lead, H, A), ``tau``
    (*lead, M), ``eps`` (*lead, M, H, A); the layers see (lead[0], tokens, ...)."""
    if model.encoder is not None:
        raise ValueError("the Kronfluence leg covers state policies (no camera encoder)")
    tau, eps, a = batch["tau"], batch["eps"], batch["actions"][..., None, :, :]
    lead, m = tau.shape[:-1], tau.shape[-1]
    t = tau[..., None, None]
    x = t * eps + (1.0 - t) * a
    b, n = lead[0], math.prod(lead[1:]) * m

    def tokens(v: torch.Tensor) -> torch.Tensor:  # (*lead, F) -> (B, L, F), draws innermost
        return v[..., None, :].expand(*lead, m, v.shape[-1]).reshape(b, n, -1)

    v = _velocity(model, x.reshape(b, n, -1), tokens(batch["obs"]), tokens(batch["task"]),
                  tau.reshape(b, n))
    return (v.reshape(x.shape) - (eps - a)).square().sum(dim=(-2, -1)).mean(dim=-1)


def _task_class() -> type:
    from kronfluence.task import Task

    class FlowTask(Task):
        """Training loss: summed per-sample losses; measurement: a rollout's summed loss."""

        def compute_train_loss(self, batch: Any, model: Any, sample: bool = False) -> Any:
            if sample:  # the true Fisher's sampled labels: not this comparison's Hessian
                raise NotImplementedError("FlowTask fits the empirical Fisher "
                                          "(FactorArguments.use_empirical_fisher=True)")
            return sample_losses(model, batch).sum()

        def compute_measurement(self, batch: Any, model: Any) -> Any:
            return (sample_losses(model, batch) * batch["mask"]).sum()

    return FlowTask


class _Items(torch.utils.data.Dataset):
    """Dict-of-tensors dataset: item i is every tensor's row i."""

    def __init__(self, tensors: dict[str, torch.Tensor]) -> None:
        self.tensors = tensors

    def __len__(self) -> int:
        return len(next(iter(self.tensors.values())))

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return {k: v[i] for k, v in self.tensors.items()}


def episode_tensors(adapter: Any, samples: Sequence[Any], num_draws: int, seed: int
                    ) -> dict[str, torch.Tensor]:
    """``adapter.collate`` of ``samples`` with their (tau, eps) draws (``draw_noise``)."""
    batch = adapter.collate(samples)
    tau, eps = draw_noise([s.sample_id for s in samples], num_draws, adapter.noise_shape, seed)
    return {"obs": batch["obs"], "task": batch["task"], "actions": batch["actions"],
            "tau": tau, "eps": eps}


def train_items(adapter: Any, per_demo: Sequence[Sequence[Any]], num_draws: int, seed: int
                ) -> tuple[_Items, np.ndarray]:
    """One item per training sample, and the demo index of each."""
    parts = [episode_tensors(adapter, s, num_draws, seed) for s in per_demo]
    owner = np.concatenate([np.full(len(s), i) for i, s in enumerate(per_demo)])
    return _Items({k: torch.cat([p[k] for p in parts]) for k in parts[0]}), owner


def rollout_items(adapter: Any, per_rollout: Sequence[Sequence[Any]], num_draws: int,
                  seed: int) -> _Items:
    """One item per rollout: its samples padded to the longest rollout, with a 0/1 ``mask``."""
    parts = [episode_tensors(adapter, s, num_draws, seed) for s in per_rollout]
    longest = max(len(s) for s in per_rollout)

    def pad(v: torch.Tensor) -> torch.Tensor:
        return torch.cat([v, v[-1:].expand(longest - len(v), *v.shape[1:])])

    out = {k: torch.stack([pad(p[k]) for p in parts]) for k in parts[0]}
    out["mask"] = torch.stack([(torch.arange(longest) < len(s)).to(torch.float32)
                               for s in per_rollout])
    return _Items(out)


def kronfluence_scores(model: FlowMatchingPolicy, train: _Items, owner: np.ndarray,
                       queries: _Items, strategy: str, work: Path, batch_size: int,
                       repeats: int = 1) -> dict[str, Any]:
    """Fit ``strategy``'s factors and the pairwise scores ``repeats`` times; the last run's
    per-demo ``S[j, i]`` (rollouts x demos, the sum of the per-sample scores) with every run's
    fit and score seconds. The model is prepared (wrapped) in place: pass a copy."""
    require_kronfluence()
    from kronfluence.analyzer import Analyzer, prepare_model
    from kronfluence.arguments import FactorArguments, ScoreArguments

    if strategy not in STRATEGIES:
        raise ValueError(f"unknown Kronfluence strategy {strategy!r}; expected {STRATEGIES}")
    task = _task_class()()
    model = prepare_model(model, task)
    analyzer = Analyzer(analysis_name=f"athena_{strategy}", model=model, task=task, cpu=True,
                        disable_tqdm=True, output_dir=str(work))
    factor_args = FactorArguments(strategy=strategy, use_empirical_fisher=True)
    score_args = ScoreArguments(damping_factor=None)  # 0.1 x mean eigenvalue
    fit_s, score_s, scores = [], [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        analyzer.fit_all_factors(factors_name=strategy, dataset=train, factor_args=factor_args,
                                 per_device_batch_size=batch_size, overwrite_output_dir=True)
        t1 = time.perf_counter()
        analyzer.compute_pairwise_scores(
            scores_name=strategy, factors_name=strategy, query_dataset=queries,
            train_dataset=train, per_device_query_batch_size=len(queries),
            per_device_train_batch_size=batch_size, score_args=score_args,
            overwrite_output_dir=True)
        scores = analyzer.load_pairwise_scores(strategy)["all_modules"]
        t2 = time.perf_counter()
        fit_s.append(t1 - t0)
        score_s.append(t2 - t1)
    per_sample = scores.to(torch.float64).numpy()
    onehot = np.eye(int(owner.max()) + 1)[owner]
    return {"strategy": strategy, "fit_s": fit_s, "score_s": score_s,
            "per_sample": per_sample, "s": per_sample @ onehot}
