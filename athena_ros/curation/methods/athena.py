"""``athena``: ATHENA's Multitask Influence Interaction (Prop. 4.1, Alg. 1): each demo's local
utility (its own task's rollouts, Eq. 2) times its cross-task utility (the other tasks')."""

from athena_ros.curation.methods.registry import INFLUENCE_NEEDS, Method, register
from athena_ros.curation.scoring import influence_scorer

METHOD = register(Method(
    "athena", "ATHENA: influence on the rollouts' returns balanced across tasks (MII)",
    influence_scorer("mii"), family="influence", needs=INFLUENCE_NEEDS, per_timestep=True,
    order=0))
