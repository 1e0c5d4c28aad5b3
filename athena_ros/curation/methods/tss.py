"""``tss``: the App. B.3 TSS baseline (gamma and aggregation from ``curation``)."""

import numpy as np

from athena_ros.curation.methods.registry import Method, register
from athena_ros.curation.scoring import ScoringInput, demo_scorer


def score(inp: ScoringInput) -> np.ndarray:
    from athena_ros.curation import baselines

    c = inp.config.curation
    return baselines.tss_scores(inp.actions, c.tss_gamma, c.tss_aggregate)


METHOD = register(Method(
    "tss", "TSS (App. B.3): smoothness of the arm and gripper actions",
    demo_scorer(score), family="baseline", order=6))
