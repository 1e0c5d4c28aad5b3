"""``oracle``: the App. B.3 Oracle baseline, shorter demos kept first."""

import numpy as np

from athena_ros.curation.methods.registry import Method, register
from athena_ros.curation.scoring import ScoringInput, demo_scorer


def score(inp: ScoringInput) -> np.ndarray:
    from athena_ros.curation import baselines

    return baselines.oracle_scores(inp.actions)


METHOD = register(Method(
    "oracle", "Oracle (App. B.3): shorter demos kept first",
    demo_scorer(score), family="baseline", order=5))
