"""Multitask Influence Interaction (Sec. 4.2, Prop. 4.1, Alg. 1) and the Global ranking.

For demo i of task c(i), with returns R_j and episode scores S[j, i]:

* local  ``Psi^c(i)     = (1/H_i) sum_{j in E_c(i)}     R_j S[j, i]``
* cross  ``Psi^all-c(i) = (1/H_i) sum_{j not in E_c(i)} R_j S[j, i]``
* within each task group, descending ranks ``r`` (1 = largest; ties share the best rank),
* utilities ``u^c = max(eps, 1 - r^c / n_c)`` and ``u^all-c = max(eps, 1 - r^all-c / (n - n_c))``
  (the paper's normalizations; with 1-based ranks the last demo of a group reaches 0 and is
  floored to eps),
* ``f_MII = u^c * u^all-c``. With K = 1 there are no other tasks and ``f = u^c``, which orders
  demos exactly as local influence.

Global (the no-MII ablation): one ranking by Eq. 2 over all rollouts. Local (CUPID-style):
``Psi^c`` alone, no rank normalization. ``MIIConfig.returns`` picks the paper's ``R = +-1`` sums
or the class-balanced form (``score.return_weights``).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.stats

from .config import MIIConfig
from .score import check_lengths, check_returns, performance_influence, return_weights

logger = logging.getLogger(__name__)


@dataclass
class DemoScores:
    """Per-demo scores (higher = keep first) and the terms they came from."""

    score: np.ndarray
    local: np.ndarray
    cross: np.ndarray | None
    u_local: np.ndarray | None
    u_cross: np.ndarray | None


def split_influence(
    s: np.ndarray,
    returns: np.ndarray,
    lengths: np.ndarray,
    demo_tasks: Sequence[str],
    rollout_tasks: Sequence[str],
    weighting: str = "paper",
) -> tuple[np.ndarray, np.ndarray]:
    """(local, cross) influence of every demo (Alg. 1, lines 4-5); s is (m, n).

    ``weighting='balanced'``: within each set (own task's / other tasks' rollouts) the mean
    over successes minus the mean over failures (``score.return_weights``) replaces the sum.
    """
    r = check_returns(returns)
    dt = np.asarray(demo_tasks, dtype=object)
    rt = np.asarray(rollout_tasks, dtype=object)
    m, n = s.shape
    if n == 0:
        raise ValueError("no demonstrations to score")
    if dt.shape != (n,) or rt.shape != (m,) or r.shape != (m,):
        raise ValueError(
            f"S is {s.shape} but got {dt.shape[0]} demo tasks, {rt.shape[0]} rollout tasks, "
            f"{r.shape[0]} returns"
        )
    h = check_lengths(lengths, n)
    tasks = sorted(set(dt))
    for task in tasks:
        if not (rt == task).any():
            k = int((dt == task).sum())
            raise ValueError(
                f"task {task!r} has {k} demos but no rollouts: its local influence is undefined"
            )
    if len(tasks) > 1:
        for task in tasks:
            if not (rt != task).any():
                raise ValueError(f"task {task!r}: no rollouts of other tasks for cross influence")
    local, cross = np.empty(n), np.empty(n)
    for task in tasks:
        idx = dt == task
        w_local = return_weights(r, weighting, rt == task, mean=False)
        w_cross = return_weights(r, weighting, rt != task, mean=False)
        local[idx] = (w_local @ s[:, idx]) / h[idx]
        cross[idx] = (w_cross @ s[:, idx]) / h[idx]
    return local, cross


def group_ranks(values: np.ndarray, groups: Sequence[str]) -> np.ndarray:
    """1-based descending ranks of ``values`` within each group; ties share the best rank."""
    g = np.asarray(groups, dtype=object)
    ranks = np.empty(len(values), dtype=np.float64)
    for task in set(g):
        idx = np.flatnonzero(g == task)
        ranks[idx] = scipy.stats.rankdata(-np.asarray(values)[idx], method="min")
    return ranks


def mii_scores(
    local: np.ndarray, cross: np.ndarray, demo_tasks: Sequence[str], epsilon: float
) -> DemoScores:
    """Prop. 4.1: ``f = max(eps, 1 - r^c/n_c) * max(eps, 1 - r^all-c/(n - n_c))``."""
    if epsilon <= 0:
        raise ValueError(f"epsilon floor must be positive, got {epsilon}")
    dt = np.asarray(demo_tasks, dtype=object)
    n = len(dt)
    n_c = np.array([(dt == t).sum() for t in dt], dtype=np.float64)
    u_local = np.maximum(epsilon, 1.0 - group_ranks(local, dt) / n_c)
    if len(set(dt)) == 1:
        return DemoScores(u_local.copy(), local, None, u_local, None)
    u_cross = np.maximum(epsilon, 1.0 - group_ranks(cross, dt) / (n - n_c))
    return DemoScores(u_local * u_cross, local, cross, u_local, u_cross)


def demo_scores(
    s: np.ndarray,
    returns: np.ndarray,
    lengths: np.ndarray,
    demo_tasks: Sequence[str],
    rollout_tasks: Sequence[str],
    cfg: MIIConfig,
) -> DemoScores:
    """Scores by ``cfg.method``: 'mii' (Prop. 4.1), 'global' (Eq. 2) or 'local' (own task,
    CUPID-style: no rank normalization); returns weighted by ``cfg.returns``. ``success``
    with no successful rollout at all carries no information (every weight 0): the paper's
    ``R = +-1`` is used instead, with a warning."""
    weighting = effective_weighting(cfg.returns, returns, warn=True)
    local, cross = split_influence(s, returns, lengths, demo_tasks, rollout_tasks, weighting)
    if cfg.method == "mii":
        return mii_scores(local, cross, demo_tasks, cfg.epsilon)
    if cfg.method == "global":
        return DemoScores(performance_influence(s, returns, lengths, weighting), local, cross,
                          None, None)
    if cfg.method == "local":
        return DemoScores(local.copy(), local, cross, None, None)
    raise ValueError(f"unknown scoring method {cfg.method!r}; expected 'mii', 'global', 'local'")


def effective_weighting(weighting: str, returns: np.ndarray, warn: bool = False) -> str:
    """The return weighting :func:`demo_scores` uses: ``weighting``, except ``success`` with
    no successful rollout at all, which carries no information (every weight 0) and falls
    back to the paper's ``R = +-1`` (logged when ``warn``)."""
    if weighting == "success" and not (check_returns(returns) > 0).any():
        if warn:
            logger.warning("mii.returns = success but no rollout succeeded: scoring with the "
                           "paper's R = +-1 (Eq. 2) instead")
        return "paper"
    return weighting
