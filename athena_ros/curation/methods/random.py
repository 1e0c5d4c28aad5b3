"""``random``: the App. B.3 Random baseline, a ranking drawn from ``curation.seed``."""

import numpy as np

from athena_ros.curation.methods.registry import Method, register
from athena_ros.curation.scoring import ScoringInput, demo_scorer


def score(inp: ScoringInput) -> np.ndarray:
    from athena_ros.curation import baselines

    return baselines.random_scores(len(inp.demos), inp.config.curation.seed)


METHOD = register(Method(
    "random", "Random (App. B.3): a seeded random ranking",
    demo_scorer(score), family="baseline", order=4))
