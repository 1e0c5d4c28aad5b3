"""Ensembles for the influence methods (``InfluenceConfig.ensemble``).

The demos are scored with the checkpoint, with the K - 1 checkpoints before it that training
kept (``policy.history``) and with the other policies listed (``ensemble.policies``: other
training seeds on the same demos), each against the same labeled rollouts, and the members'
scores are standardized within each task and averaged (``influence.ensemble``).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from athena_ros.curation.usable import CurationError

log = logging.getLogger(__name__)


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


def checkpoint_ensemble(scores: np.ndarray, checkpoint: Path, demos: list[Any],
                        rollouts: list[Any], cfg: Any, run: Callable[..., Any]
                        ) -> tuple[np.ndarray, int]:
    """The ensemble of ``scores`` (the checkpoint's) with the kept checkpoints before it and
    the other policies: each member's scores by ``run(model, checkpoint, demos, rollouts)``,
    standardized within the task and averaged
    (:func:`athena_ros.influence.ensemble.ensemble_scores`); and the episodes the members
    featurized."""
    from athena_ros.curation.checkpoints import checkpoint_id
    from athena_ros.influence.ensemble import ensemble_scores

    own = checkpoint_id(checkpoint)
    kept = (ensemble_members(checkpoint, cfg.ensemble.checkpoints,
                             lambda p: checkpoint_id(p) == own)
            if cfg.ensemble.checkpoints > 1 else [])
    others = [Path(p) for p in cfg.ensemble.policies]
    if missing := [str(p) for p in others if not p.is_dir()]:
        raise CurationError(f"ensemble.policies: no checkpoint directory {missing}")
    members, featurized = [scores], 0
    for member in kept + others:
        def score(model: Any, ckpt: Path) -> tuple[np.ndarray, list[str], int]:
            r = run(model, ckpt, demos, rollouts)
            return r.scores.score, r.demo_ids, r.featurized

        values, more = member_scores(member, demos, rollouts, cfg, score)
        members.append(values)
        featurized += more
    log.info("ensemble of %d members (%d kept checkpoints, %d other policies)", len(members),
             len(kept), len(others))
    return ensemble_scores(members, [d.task for d in demos]), featurized
