"""``curate --method self_influence``: demos ranked by their self-influence under a checkpoint
(``influence.self_influence``), the most self-influential removed first; no rollouts needed."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from athena_ros.curation.usable import CurationError
from athena_ros.episodes.reader import Episode
from athena_ros.influence.config import InfluenceConfig

log = logging.getLogger(__name__)


def self_influence_scores(
    checkpoint: Path, demos: list[Episode], cfg: InfluenceConfig, plugin: str | None,
    skipped: list[str],
) -> tuple[np.ndarray, list[Episode], int]:
    """``-SI_i`` of the demos that could be scored, those demos, and how many were featurized
    (not found in the feature store); unusable demos are appended to ``skipped``."""
    from athena_ros.curation.job import _adapter, checkpoint_id
    from athena_ros.influence.self_influence import compute_self_influence

    model, demos, _ = _adapter(checkpoint, demos, [], cfg, plugin, skipped)
    if not demos:
        raise CurationError(f"no usable demos left: {'; '.join(skipped[-3:])}")
    try:
        result = compute_self_influence(model, {e.episode_id: e for e in demos}, cfg,
                                        checkpoint=checkpoint_id(checkpoint))
    except ValueError as exc:  # nothing featurizable
        raise CurationError(f"{checkpoint}: {exc}") from None
    paths = {e.episode_id: e.path for e in demos}
    for eid, reason in result.skipped.items():
        skipped.append(f"{paths[eid]}: {reason}")
        log.warning("skipping %s", skipped[-1])
    order = {eid: k for k, eid in enumerate(result.demo_ids)}
    demos = [d for d in demos if d.episode_id in order]
    return -np.array([result.values[order[d.episode_id]] for d in demos]), demos, \
        result.featurized
