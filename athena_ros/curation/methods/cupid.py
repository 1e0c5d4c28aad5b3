"""``cupid``: CUPID-style per-task influence: a demo's own task's rollouts only, no rank
normalization, R = +-1, the rollouts' loss on their executed chunks as the test quantity."""

from athena_ros.curation.methods.registry import INFLUENCE_NEEDS, Method, register
from athena_ros.curation.scoring import influence_scorer

METHOD = register(Method(
    "cupid", "CUPID-style per-task influence (own task's rollouts, their loss, R = +-1)",
    influence_scorer("local", cupid=True), family="influence", needs=INFLUENCE_NEEDS,
    per_timestep=True, order=2))
