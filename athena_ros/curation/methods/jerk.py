"""``jerk``: an offline scorer of the actions' jerk (:mod:`athena_ros.curation.smoothness`)."""

import numpy as np

from athena_ros.curation.methods.registry import Method, register
from athena_ros.curation.scoring import ScoringInput, demo_scorer


def score(inp: ScoringInput) -> np.ndarray:
    from athena_ros.curation import smoothness

    return smoothness.jerk_scores(inp.actions, inp.tasks)


METHOD = register(Method(
    "jerk", "the actions' jerk, the jerkiest removed first",
    demo_scorer(score), family="offline", order=8))
