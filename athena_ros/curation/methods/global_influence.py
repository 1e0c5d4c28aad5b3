"""``global``: one ranking by raw performance influence (Eq. 2 over all rollouts, no MII): the
ablation that shows task collapse (App. B.3)."""

from athena_ros.curation.methods.registry import INFLUENCE_NEEDS, Method, register
from athena_ros.curation.scoring import influence_scorer

METHOD = register(Method(
    "global", "performance influence over all rollouts, no MII (Eq. 2)",
    influence_scorer("global"), family="influence", needs=INFLUENCE_NEEDS, per_timestep=True,
    order=1))
