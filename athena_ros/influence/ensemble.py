"""Ensembles of demo scores over checkpoints or training seeds (TracIn / TRAK style).

Scores of different models live on different scales (gradient norms change along training),
so each member's scores are standardized within each task before the average:
``z_i = (x_i - mean_c(i)) / std_c(i)`` over the demos of demo i's task (population std; a task
whose scores are all equal contributes 0), and the ensemble score is the mean of the members'
``z``. Selection keeps the highest ensemble scores, as for one model.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def standardize_within_task(scores: Sequence[float], tasks: Sequence[str]) -> np.ndarray:
    """Scores minus their task's mean, divided by their task's standard deviation."""
    x = np.asarray(scores, dtype=np.float64)
    t = np.asarray(tasks, dtype=object)
    if x.shape != t.shape:
        raise ValueError(f"{x.shape[0]} scores but {t.shape[0]} tasks")
    out = np.zeros_like(x)
    for task in set(t):
        idx = t == task
        sd = x[idx].std()
        if sd > 0:
            out[idx] = (x[idx] - x[idx].mean()) / sd
    return out


def ensemble_scores(members: Sequence[Sequence[float]], tasks: Sequence[str]) -> np.ndarray:
    """Mean over the members of their within-task standardized scores."""
    if not members:
        raise ValueError("an ensemble needs at least one member")
    return np.mean([standardize_within_task(m, tasks) for m in members], axis=0)
