"""``athena_outlier``: ATHENA's scores screened by the action-outlier score
(:mod:`athena_ros.curation.screen`): a demo low in either is removed first."""

from athena_ros.curation.methods.registry import INFLUENCE_NEEDS, Method, register
from athena_ros.curation.scoring import Scored, ScoringInput, influence_scorer

_athena = influence_scorer("mii")


def score(inp: ScoringInput) -> Scored:
    from athena_ros.curation.screen import screened

    out = _athena(inp)
    out.scores = screened(out.scores, out.demos, inp.details)
    return out


METHOD = register(Method(
    "athena_outlier", "ATHENA screened by the action-outlier score (either low: removed first)",
    score, family="screened", needs=INFLUENCE_NEEDS, order=12))
