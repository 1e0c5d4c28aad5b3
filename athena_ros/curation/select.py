"""Selection at a filtering ratio rho (the fraction of demos REMOVED, the paper's convention).

``n_remove = floor(rho * n + 1/2)`` (round half up); the top ``n - n_remove`` demos by score
are kept. Ties are broken by episode id (ascending), so the result does not depend on the
order the demos were given in.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from athena_ros.curation.methods.registry import check_ratio


@dataclass
class Selection:
    kept: list[str]  # in rank order, best first
    removed: list[str]  # in rank order
    per_task_kept: dict[str, int]
    per_task_total: dict[str, int]


def select(
    episode_ids: Sequence[str], scores: np.ndarray, tasks: Sequence[str], rho: float
) -> Selection:
    """Keep the top ``(1 - rho)`` of demos by ``scores`` (higher is better); ``rho`` in [0, 1)
    (:func:`~athena_ros.curation.methods.registry.check_ratio`)."""
    ids = [str(e) for e in episode_ids]
    sc = np.asarray(scores, dtype=np.float64)
    check_ratio(rho)
    if sc.shape != (len(ids),) or len(tasks) != len(ids):
        raise ValueError(f"{len(ids)} ids, {sc.shape} scores and {len(tasks)} tasks differ")
    if len(set(ids)) != len(ids):
        raise ValueError("episode ids are not unique")
    if not np.isfinite(sc).all():
        bad = [ids[i] for i in np.flatnonzero(~np.isfinite(sc))[:5]]
        raise FloatingPointError(f"non-finite scores for demos {bad}")
    order = sorted(range(len(ids)), key=lambda i: (-sc[i], ids[i]))
    n_keep = len(ids) - math.floor(rho * len(ids) + 0.5)
    kept = [ids[i] for i in order[:n_keep]]
    removed = [ids[i] for i in order[n_keep:]]
    task_of = dict(zip(ids, (str(t) for t in tasks), strict=True))
    total = Counter(task_of.values())
    counts = Counter(task_of[e] for e in kept)
    return Selection(kept, removed, {t: counts.get(t, 0) for t in sorted(total)},
                     dict(sorted(total.items())))
