"""``outlier``: an offline scorer, the actions' multivariate outlier score within their task
(:mod:`athena_ros.curation.outlier`)."""

import numpy as np

from athena_ros.curation.methods.registry import Method, register
from athena_ros.curation.scoring import ScoringInput, demo_scorer


def score(inp: ScoringInput) -> np.ndarray:
    from athena_ros.curation import outlier

    return outlier.outlier_scores(inp.actions, inp.tasks)


METHOD = register(Method(
    "outlier", "multivariate outlier score of the actions within their task",
    demo_scorer(score), family="offline", order=10))
