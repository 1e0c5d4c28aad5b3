"""``self_influence``: demos ranked by their self-influence under a checkpoint
(:mod:`athena_ros.influence.self_influence`), the most self-influential removed first; no
rollouts needed."""

import logging

import numpy as np

from athena_ros.curation.checkpoints import checkpoint_id
from athena_ros.curation.methods.registry import Method, register
from athena_ros.curation.scoring import Scored, ScoringInput, policy_adapter, require_checkpoint
from athena_ros.curation.usable import CurationError

log = logging.getLogger(__name__)


def score(inp: ScoringInput) -> Scored:
    """``-SI_i`` of the demos that could be scored; unusable demos go to ``skipped``."""
    from athena_ros.influence.self_influence import compute_self_influence

    checkpoint = require_checkpoint(inp)
    model, demos, _ = policy_adapter(inp, [])
    if not demos:
        raise CurationError(f"no usable demos left: {'; '.join(inp.skipped[-3:])}")
    try:
        result = compute_self_influence(model, {e.episode_id: e for e in demos}, inp.config,
                                        checkpoint=checkpoint_id(checkpoint))
    except ValueError as exc:  # nothing featurizable
        raise CurationError(f"{checkpoint}: {exc}") from None
    inp.details["coverage"] = result.coverage
    paths = {e.episode_id: e.path for e in demos}
    for eid, reason in result.skipped.items():
        inp.skipped.append(f"{paths[eid]}: {reason}")
        log.warning("skipping %s", inp.skipped[-1])
    order = {eid: k for k, eid in enumerate(result.demo_ids)}
    demos = [d for d in demos if d.episode_id in order]
    values = -np.array([result.values[order[d.episode_id]] for d in demos])
    return Scored(values, demos, [], result.featurized)


METHOD = register(Method(
    "self_influence", "self-influence under the checkpoint, the highest removed first",
    score, family="offline", needs=frozenset({"checkpoint", "policy"}), order=11))
