"""``sparc``: an offline scorer, the spectral arc length of the actions
(:mod:`athena_ros.curation.smoothness`)."""

import numpy as np

from athena_ros.curation.methods.registry import Method, register
from athena_ros.curation.scoring import ScoringInput, demo_scorer


def score(inp: ScoringInput) -> np.ndarray:
    from athena_ros.curation import smoothness

    return smoothness.sparc_scores(inp.actions, inp.tasks)


METHOD = register(Method(
    "sparc", "the actions' SPARC smoothness",
    demo_scorer(score), family="offline", order=9))
