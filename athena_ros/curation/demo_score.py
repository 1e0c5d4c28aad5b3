"""Demo-SCORE (Chen et al. 2025): a classifier of the policy's successful vs failed rollouts
scores the demos.

A small classifier (an MLP, or logistic regression with ``hidden=0``) learns P(success | state)
from every state of the labeled rollouts, classes weighted equally. As in Demo-SCORE, k-fold
cross-validation over whole rollouts picks the checkpoint: the epoch with the lowest held-out
loss averaged over folds; the classifier is then retrained on all rollouts for that many
epochs. A demo's score is the mean predicted success over its states (higher = kept first).
With rollouts of one class only there is nothing to learn and every demo gets that class.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import nn

if TYPE_CHECKING:
    from athena_ros.episodes import Episode
    from athena_ros.influence.config import CurationConfig

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DemoScoreSettings:
    hidden: int = 32  # 0: logistic regression
    epochs: int = 30  # most epochs; cross-validation picks how many
    folds: int = 3
    lr: float = 3e-3
    weight_decay: float = 1e-3
    batch_size: int = 256
    seed: int = 0


@dataclass
class DemoScoreResult:
    scores: np.ndarray  # (n_demos,) mean predicted success over each demo's states
    epochs: int  # the epoch count cross-validation chose
    cv_loss: list[float]  # held-out loss after each epoch, mean over folds


def _model(dim: int, hidden: int) -> nn.Module:
    if hidden <= 0:
        return nn.Linear(dim, 1)
    return nn.Sequential(nn.Linear(dim, hidden), nn.SiLU(), nn.Linear(hidden, hidden), nn.SiLU(),
                         nn.Linear(hidden, 1))


def _weights(y: torch.Tensor) -> torch.Tensor:
    """Per-state weights giving each class half of the total weight."""
    pos = y.sum().clamp_min(1.0)
    neg = (1.0 - y).sum().clamp_min(1.0)
    return torch.where(y > 0.5, 0.5 / pos, 0.5 / neg)


def _train(x: torch.Tensor, y: torch.Tensor, s: DemoScoreSettings, epochs: int, seed: int,
           held_out: tuple[torch.Tensor, torch.Tensor] | None = None) -> tuple[nn.Module,
                                                                                list[float]]:
    """Train for ``epochs``; the held-out weighted loss after each epoch when given."""
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    model = _model(x.shape[1], s.hidden)
    opt = torch.optim.Adam(model.parameters(), lr=s.lr, weight_decay=s.weight_decay)
    w = _weights(y) * len(y)
    losses = []
    for _ in range(epochs):
        model.train()
        for idx in torch.randperm(len(y), generator=gen).split(s.batch_size):
            logits = model(x[idx])[:, 0]
            loss = (nn.functional.binary_cross_entropy_with_logits(
                logits, y[idx], reduction="none") * w[idx]).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        if held_out is not None:
            hx, hy = held_out
            with torch.no_grad():
                hl = nn.functional.binary_cross_entropy_with_logits(
                    model(hx)[:, 0], hy, reduction="none")
                losses.append(float((hl * _weights(hy)).sum()))
    return model.eval(), losses


def _folds(labels: np.ndarray, k: int, seed: int) -> list[np.ndarray]:
    """Episode indices of ``k`` folds, stratified by label (each class dealt round-robin)."""
    rng = np.random.default_rng(seed)
    folds: list[list[int]] = [[] for _ in range(k)]
    offset = 0
    for cls in (True, False):
        idx = rng.permutation(np.flatnonzero(labels == cls))
        for j, i in enumerate(idx):
            folds[(j + offset) % k].append(int(i))
        offset += len(idx)
    return [np.array(sorted(f), dtype=int) for f in folds if f]


def demo_score(
    rollout_states: Sequence[np.ndarray], rollout_success: Sequence[bool],
    demo_states: Sequence[np.ndarray], settings: DemoScoreSettings | None = None,
) -> DemoScoreResult:
    """Demo-SCORE scores of demos from (T_j, D) rollout states labeled success / failure."""
    s = settings or DemoScoreSettings()
    labels = np.asarray(rollout_success, dtype=bool)
    if len(labels) != len(rollout_states):
        raise ValueError(f"{len(rollout_states)} rollouts but {len(labels)} labels")
    if len(labels) == 0:
        raise ValueError("Demo-SCORE needs labeled rollouts")
    if s.folds < 2 or s.epochs < 1:
        raise ValueError(f"Demo-SCORE needs folds >= 2 and epochs >= 1, got {s}")
    if labels.all() or not labels.any():  # one class: nothing to separate, every demo alike
        return DemoScoreResult(np.full(len(demo_states), float(labels[0])), 0, [])
    states = [np.asarray(a, dtype=np.float32) for a in rollout_states]
    allx = np.concatenate(states)
    mean, std = allx.mean(0), np.maximum(allx.std(0), 1e-3)

    def tensors(eps: Sequence[int]) -> tuple[torch.Tensor, torch.Tensor]:
        x = np.concatenate([(states[j] - mean) / std for j in eps])
        y = np.concatenate([np.full(len(states[j]), float(labels[j])) for j in eps])
        return torch.from_numpy(x.astype(np.float32)), torch.from_numpy(y.astype(np.float32))

    k = min(s.folds, int(labels.sum()), int((~labels).sum()))
    cv = np.array([])
    if k >= 2:  # with a single success (or failure) there is nothing to hold out
        curves = []
        for f, held in enumerate(_folds(labels, k, s.seed)):
            train = np.setdiff1d(np.arange(len(labels)), held)
            _, losses = _train(*tensors(train), s, s.epochs, s.seed + 1 + f, tensors(held))
            curves.append(losses)
        cv = np.mean(np.array(curves), axis=0)
    best = int(np.argmin(cv)) + 1 if len(cv) else s.epochs
    model, _ = _train(*tensors(range(len(labels))), s, best, s.seed)
    scores = []
    with torch.no_grad():
        for d in demo_states:
            x = torch.from_numpy(((np.asarray(d, dtype=np.float32) - mean) / std)
                                 .astype(np.float32))
            scores.append(float(torch.sigmoid(model(x)[:, 0]).mean()))
    return DemoScoreResult(np.array(scores), best, [float(v) for v in cv])


def episode_scores(demos: list[Episode], rollouts: list[Episode], c: CurationConfig
                   ) -> np.ndarray:
    """Demo-SCORE of ``demos`` over states ``[observation, task one-hot]`` of the labeled
    ``rollouts``, with the settings of ``c``."""
    tasks = sorted({e.task for e in demos + rollouts})

    def states(e: Episode) -> np.ndarray:
        obs = e.observations()
        onehot = np.zeros((len(obs), len(tasks)))
        onehot[:, tasks.index(e.task)] = 1.0
        return np.concatenate([obs, onehot], axis=1)

    settings = DemoScoreSettings(hidden=c.demo_score_hidden, epochs=c.demo_score_epochs,
                                 folds=c.demo_score_folds, lr=c.demo_score_lr,
                                 weight_decay=c.demo_score_weight_decay, seed=c.seed)
    result = demo_score([states(e) for e in rollouts], [bool(e.success) for e in rollouts],
                        [states(d) for d in demos], settings)
    if result.epochs == 0:
        log.warning("demo_score: the rollouts are all %s; every demo scores the same",
                    "successes" if rollouts[0].success else "failures")
    else:
        log.info("demo_score: classifier trained for %d epochs (chosen by %d-fold CV)",
                 result.epochs, c.demo_score_folds)
    return result.scores
