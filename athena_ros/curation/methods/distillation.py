"""``distillation``: the App. B.3 Distillation baseline, the deviation from the task's mean
resampled trajectory."""

import numpy as np

from athena_ros.curation.methods.registry import Method, register
from athena_ros.curation.scoring import ScoringInput, demo_scorer


def score(inp: ScoringInput) -> np.ndarray:
    from athena_ros.curation import baselines

    c = inp.config.curation
    return baselines.distillation_scores(inp.actions, inp.tasks, c.resample_length)


METHOD = register(Method(
    "distillation", "Distillation (App. B.3): closeness to the task's mean trajectory",
    demo_scorer(score), family="baseline", order=7))
