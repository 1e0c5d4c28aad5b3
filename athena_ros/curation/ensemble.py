"""Checkpoint ensembles for the influence methods (``InfluenceConfig.ensemble``).

The demos are scored with the checkpoint and with the K - 1 checkpoints before it that
training kept (``policy.history``), each against the same labeled rollouts, and the members'
scores are standardized within each task and averaged (``influence.ensemble``).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from athena_ros.curation.usable import CurationError


def ensemble_members(checkpoint: Path, k: int, same: Callable[[Path], bool]) -> list[Path]:
    """The K - 1 kept checkpoints before ``checkpoint``, newest last; ``same(path)`` tells a
    copy of ``checkpoint`` itself (the history's newest entry), which is left out."""
    from athena_ros.policy.history import history

    older = [p for p in history(checkpoint) if not same(p)]
    if len(older) < k - 1:
        raise CurationError(
            f"ensemble.checkpoints = {k} needs {k - 1} earlier checkpoints in "
            f"{Path(checkpoint) / 'history'}, found {len(older)}; train with "
            f"`athena-ros train --keep-checkpoints {k}` or set ensemble.checkpoints: 1")
    return older[len(older) - (k - 1):]


def member_scores(member: Path, demos: list[Any], rollouts: list[Any], cfg: Any,
                  score: Callable[[Any, Path], tuple[np.ndarray, list[str], int]]
                  ) -> tuple[np.ndarray, int]:
    """One member's scores in the order of ``demos`` and the episodes it featurized;
    ``score(adapter, checkpoint)`` runs the influence pipeline on the member's adapter."""
    from athena_ros.policy.adapter import FlowMatchingAdapter
    from athena_ros.policy.checkpoint import CheckpointError, load_policy

    try:
        adapter = FlowMatchingAdapter(load_policy(member))
    except CheckpointError as exc:
        raise CurationError(f"ensemble member {member}: {exc}") from None
    values, ids, featurized = score(adapter, member)
    where = {e: k for k, e in enumerate(ids)}
    if missing := [d.episode_id for d in demos if d.episode_id not in where]:
        raise CurationError(f"ensemble member {member} could not score demos {missing[:3]}")
    return np.array([values[where[d.episode_id]] for d in demos]), featurized
