"""``athena_outlier``: ATHENA's ranking with the action-outlier screen in front of it.

Influence sees what only the rollouts show (a smooth, plausible demo that teaches the wrong
placement); the multivariate outlier score of the actions (``curation.outlier``) sees what
the actions alone show (correlated label noise, a gripper that opens too early) and is blind
to the first kind. A demo is removed first when *either* puts it low in its task:

    u_ik = (r_ik - 1/2) / n_t        (r_ik: mid-rank of demo i's score k within its task t)
    S_i  = min_k u_ik + mean_k u_ik / (4 n_t)

Ranks make the two scores comparable (the outlier distances are heavy-tailed, ATHENA's MII
score is already rank-normalized, Prop. 4.1), and within-task ranks keep tasks comparable as
MII's do. Ties of the minimum (a multiple of 1/(2 n_t)) are broken by the mean rank; the
second term is below 1/(4 n_t) and cannot reorder distinct minima.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy.stats import rankdata


def task_ranks(scores: np.ndarray, tasks: Sequence[str]) -> np.ndarray:
    """``(mid-rank - 1/2) / n_t`` of each score within its task: in (0, 1), higher is better."""
    sc = np.asarray(scores, dtype=np.float64)
    t = np.asarray(tasks, dtype=object)
    if sc.shape != (len(t),):
        raise ValueError(f"{sc.shape} scores for {len(t)} task labels")
    out = np.empty(len(sc))
    for task in set(t.tolist()):
        idx = np.flatnonzero(t == task)
        out[idx] = (rankdata(sc[idx]) - 0.5) / len(idx)
    return out


def min_rank(scores: Sequence[np.ndarray], tasks: Sequence[str]) -> np.ndarray:
    """``S_i`` of the module docstring for the scorers ``scores`` (each: higher is better)."""
    if not scores:
        raise ValueError("min_rank needs at least one score vector")
    u = np.stack([task_ranks(s, tasks) for s in scores])
    counts = Counter(str(t) for t in tasks)
    n_task = np.array([counts[str(t)] for t in tasks], dtype=np.float64)
    return u.min(axis=0) + u.mean(axis=0) / (4.0 * n_task)


#: The names of ``screened``'s ranks in a curation's report, in the order of its scorers.
SCREENS = ("athena_rank", "outlier_rank")


def screened(athena: np.ndarray, demos: Sequence[Any],
             details: dict[str, Any] | None = None) -> np.ndarray:
    """``S_i`` of ATHENA's scores and the outlier score (``curation.outlier``) of the demos'
    actions (episodes with ``task`` and ``actions``, in the order of ``athena``). Each
    screen's ``u_ik`` goes into ``details["components"]`` beside ATHENA's MII terms, so that
    the report shows which screen put a demo low."""
    from athena_ros.curation.outlier import outlier_scores

    tasks = [d.task for d in demos]
    scores = [athena, outlier_scores([d.actions for d in demos], tasks)]
    if details is not None:
        components = details.setdefault("components", {})
        for name, sc in zip(SCREENS, scores, strict=True):
            for d, u in zip(demos, task_ranks(sc, tasks), strict=True):
                components.setdefault(d.episode_id, {})[name] = float(u)
    return min_rank(scores, tasks)
