"""Dataset recipes: a benchmark pool or a pretraining corpus, as one YAML in config/.

A recipe is a defect-mix file (``tasks``, ``defect_params``, ``family_defect_params``,
``task_defect_params``; :func:`athena_ros.sim.dataset.load_task_mix` reads it as ``--mix``)
with the dataset's size and seed and what the tests check about it::

    kind: pool | pretrain
    seed: 0                     # plan_dataset's seed: episode seeds and order
    episodes_per_task: 80
    harmful: [jitter, blind]    # the defect kinds that count as harmful
    only_successful: false      # leave failed expert episodes out (a clean corpus)
    expert_success: {task: 0.9} # the stated minimum success of each task's clean expert

:func:`corpus_specs` yields a recipe's episode specs and :func:`generate_corpus` runs them
in memory, without ROS; :func:`athena_ros.sim.record.record_recipe` writes them as a dataset.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from typing import NamedTuple

import yaml

from athena_ros.sim import defects
from athena_ros.sim.tasks import TASKS, instance_key

POOL = "sim_pool_multitask.yaml"
PRETRAIN = "sim_pretrain.yaml"


class EpisodeSpec(NamedTuple):
    """One planned episode: which task, from which reset seed, with which defect."""

    task: str
    seed: int
    defect: str

    @property
    def instance(self) -> str:
        """The task instance it starts from (:func:`athena_ros.sim.tasks.instance_key`)."""
        return instance_key(self.task, self.seed)


@dataclass(frozen=True)
class Recipe:
    """A recipe file, validated."""

    path: str
    kind: str
    seed: int
    episodes_per_task: int
    mix: dict[str, dict[str, float]]
    harmful: tuple[str, ...]
    expert_success: dict[str, float]
    only_successful: bool = False

    @property
    def tasks(self) -> list[str]:
        return list(self.mix)

    def plan(self) -> list[EpisodeSpec]:
        """Every episode of the recipe, in the order ``plan_dataset`` gives (deterministic)."""
        from athena_ros.sim.dataset import plan_dataset

        return [EpisodeSpec(*spec) for spec in
                plan_dataset(self.tasks, self.episodes_per_task, self.mix, self.seed)]

    def instances(self) -> set[str]:
        """The task instances the recipe's episodes start from."""
        return {spec.instance for spec in self.plan()}

    def harmful_share(self) -> float:
        """Fraction of the planned episodes whose defect is one of ``harmful``."""
        plan = self.plan()
        return sum(spec.defect in self.harmful for spec in plan) / len(plan)


def recipe_path(name_or_path: str) -> str:
    """A recipe file: a path, or a file name under config/ (``sim_pretrain.yaml``)."""
    from athena_ros.sim.dataset import default_config_path

    return name_or_path if os.path.isfile(name_or_path) else default_config_path(name_or_path)


def load_recipe(name_or_path: str = POOL) -> Recipe:
    """Read and validate a recipe (see the module docstring).

    Raises ValueError for a missing or bad field, an unknown task or defect, or a stated
    expert rate for a task the recipe does not contain.
    """
    from athena_ros.sim.dataset import load_task_mix

    path = recipe_path(name_or_path)
    with open(path) as f:
        config = yaml.safe_load(f)
    mix = load_task_mix(path)
    try:
        kind = str(config["kind"])
        seed = int(config["seed"])
        episodes = int(config["episodes_per_task"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(
            f"{path}: a recipe needs kind, seed and episodes_per_task ({exc})") from None
    if episodes < 1:
        raise ValueError(f"{path}: episodes_per_task must be at least 1")
    harmful = tuple(config.get("harmful") or ())
    for defect in harmful:
        defects.check_defect(defect)
    rates = {str(t): float(r) for t, r in (config.get("expert_success") or {}).items()}
    if extra := sorted(set(rates) - set(mix)):
        raise ValueError(f"{path}: expert_success names tasks not in the recipe: {extra}")
    return Recipe(path, kind, seed, episodes, mix, harmful, rates,
                  bool(config.get("only_successful", False)))


def corpus_specs(name_or_path: str = PRETRAIN) -> Iterator[EpisodeSpec]:
    """The (task, seed, defect) episode specs of a recipe, the pretraining corpus by
    default; run one with ``run_expert(*spec)``."""
    yield from load_recipe(name_or_path).plan()


def generate_corpus(name_or_path: str = PRETRAIN, sim=None, limit: int | None = None):
    """Run a recipe's episodes in memory, one shared simulator, no ROS: yields
    :class:`athena_ros.sim.dataset.ExpertEpisode` s in plan order (failed ones left out when
    the recipe says ``only_successful``). ``limit`` stops after that many specs.
    About 0.05 s of one core per episode (no rendering)."""
    from athena_ros.sim.dataset import load_defect_params, run_expert
    from athena_ros.sim.env import AlohaSim

    recipe = load_recipe(name_or_path)
    sim = sim or AlohaSim()
    params = {t: load_defect_params(recipe.path, t) for t in recipe.tasks}
    for spec in recipe.plan()[:limit]:
        episode = run_expert(spec.task, spec.seed, spec.defect, sim, params[spec.task][spec.defect])
        if episode.success or not recipe.only_successful:
            yield episode


def task_families(tasks: list[str] | None = None) -> dict[str, list[str]]:
    """family -> its task names (all tasks, or those of ``tasks``), in registry order."""
    out: dict[str, list[str]] = {}
    for name, spec in TASKS.items():
        if tasks is None or name in tasks:
            out.setdefault(spec.family, []).append(name)
    return out
