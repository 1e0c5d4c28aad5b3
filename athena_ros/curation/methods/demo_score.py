"""``demo_score``: Demo-SCORE's rollout-state classifier (:mod:`athena_ros.curation.demo_score`):
a demo scores how much its states look like successful rollouts' states."""

from athena_ros.curation.methods.registry import Method, register
from athena_ros.curation.scoring import Scored, ScoringInput, labeled_rollouts
from athena_ros.curation.usable import CurationError, enough_rollouts, observable
from athena_ros.episodes import facts as F


def score(inp: ScoringInput) -> Scored:
    from athena_ros.curation.demo_score import episode_scores

    labeled = labeled_rollouts(inp)
    demos, labeled = observable(inp.demos, inp.skipped), observable(labeled, inp.skipped)
    if not demos:
        raise CurationError(f"{inp.bags}: no usable demos left: {'; '.join(inp.skipped[-3:])}")
    rollouts = [e for e in inp.episodes if e.kind == F.KIND_ROLLOUT]
    enough_rollouts(inp.bags, labeled, rollouts, inp.min_rollouts, inp.skipped)
    return Scored(episode_scores(demos, labeled, inp.config.curation), demos, labeled)


METHOD = register(Method(
    "demo_score", "Demo-SCORE: a classifier of successful vs failed rollout states",
    score, family="rollout", needs=frozenset({"rollouts"}), order=3))
