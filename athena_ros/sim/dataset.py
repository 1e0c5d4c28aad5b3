"""Expert episodes and datasets of a defect mix (config/sim_tasks.yaml)."""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import yaml

from athena_ros.sim import defects
from athena_ros.sim.env import AlohaSim, Observation
from athena_ros.sim.experts import build_plan, interpolate
from athena_ros.sim.tasks import TASKS

log = logging.getLogger(__name__)

CONFIG_NAME = "sim_tasks.yaml"
# Demo seeds start here, so evaluation on seeds below it never replays a demo's cube pose.
DEMO_SEED_BASE = 1_000_000


@dataclass
class ExpertEpisode:
    """One scripted demonstration: observation before each action, and the actions."""

    task: str
    seed: int
    defect: str  # one of defects.DEFECTS
    observations: list[Observation]
    actions: np.ndarray  # (T, 14) recorded action labels (the leader arm's readings)
    success: bool  # success predicate after the last action
    ground_truth: dict = field(default_factory=dict)  # defect details, JSON-serializable
    # (T, 14) targets the follower executed, when they differ from the labels (jitter);
    # None: the labels were executed. Replays of the demo should execute these.
    executed: np.ndarray | None = None
    # what ``run_expert``'s ``observe`` returned at each observation (camera frames), or empty
    frames: list = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.actions)


def default_config_path(name: str = CONFIG_NAME) -> str:
    """config/<name> (default sim_tasks.yaml) of the source tree, else the installed
    share/athena_ros/config (:func:`athena_ros.config_files.config_path`)."""
    from athena_ros.config_files import config_path

    return config_path(name)


def _load_config(path: str) -> dict[str, Any]:
    with open(path) as f:
        config = yaml.safe_load(f)
    if not isinstance(config, dict) or "tasks" not in config:
        raise ValueError(f"{path}: expected a mapping with a 'tasks' section")
    return config


def load_task_mix(path: str | None = None) -> dict[str, dict[str, float]]:
    """task -> defect -> fraction, validated (known names, fractions summing to 1)."""
    path = path or default_config_path()
    mix: dict[str, dict[str, float]] = {}
    for task, fractions in _load_config(path)["tasks"].items():
        if task not in TASKS:
            raise ValueError(f"{path}: unknown task {task!r}")
        for defect in fractions:
            defects.check_defect(defect)
        total = sum(float(v) for v in fractions.values())
        if abs(total - 1.0) > 1e-6 or min(fractions.values()) < 0:
            raise ValueError(f"{path}: {task} fractions must be >= 0 and sum to 1, got {total}")
        mix[task] = {d: float(fractions.get(d, 0.0)) for d in defects.DEFECTS}
    return mix


def load_defect_params(path: str | None = None, task: str | None = None) -> dict[str, dict]:
    """defect -> strength parameters: ``defect_params``, updated for ``task`` by its
    family's entry in ``family_defect_params``, then by its own in ``task_defect_params``."""
    path = path or default_config_path()
    config = _load_config(path)
    base = config.get("defect_params") or {}
    layers = []
    if task:
        family = TASKS[task].family if task in TASKS else None
        layers = [(config.get("family_defect_params") or {}).get(family) or {},
                  (config.get("task_defect_params") or {}).get(task) or {}]
    for defect in [*base, *(d for layer in layers for d in layer)]:
        defects.check_defect(defect)
    params = {d: dict(base.get(d) or {}) for d in defects.DEFECTS}
    for layer in layers:
        for defect, values in layer.items():
            params[defect].update(values or {})
    return params


def run_expert(
    task: str,
    seed: int,
    defect: str = "clean",
    sim: AlohaSim | None = None,
    defect_params: dict | None = None,
    observe: Callable[[AlohaSim], Any] | None = None,
) -> ExpertEpisode:
    """Reset ``task`` at ``seed``, run its scripted expert with ``defect``, record it.

    ``defect_params`` are that defect's strengths; None reads the task's from the default
    config. ``observe(sim)`` (e.g. rendering the cameras) is called at every recorded
    observation, its results kept in ``frames``.
    The defect's random draws depend only on (task, seed, defect).
    """
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; known: {sorted(TASKS)}")
    defects.check_defect(defect)
    params = load_defect_params(task=task)[defect] if defect_params is None else defect_params
    params = defects.effective_params(defect, params)
    sim = sim or AlohaSim()
    obs = sim.reset(task, seed)
    rng = np.random.default_rng([int(seed), TASKS[task].seed_salt, defects.DEFECTS.index(defect)])
    options, truth = defects.plan_options(defect, params, rng, TASKS[task])
    segments = build_plan(task, sim, options)
    segments, more = defects.edit_segments(defect, segments, params, rng, TASKS[task].max_steps,
                                           obs.qpos)
    truth.update(more)
    actions = interpolate(obs.qpos, segments)
    actions, more = defects.edit_actions(defect, actions, params, rng)
    truth.update(more)
    labels, more = defects.edit_labels(defect, actions, params, rng, truth.get("defect_frames"))
    truth.update(more)
    observations, frames = [], []
    for a in actions:
        observations.append(obs)
        if observe is not None:
            frames.append(observe(sim))
        obs = sim.step(a)
    success = sim.success()
    truth = {"defect": defect, "params": params, **truth}
    log.debug("%s seed %d %s: %d steps, success %s", task, seed, defect, len(actions), success)
    executed = None if labels is actions else actions
    return ExpertEpisode(task, int(seed), defect, observations, labels, success, truth, executed,
                         frames)


def plan_dataset(
    tasks: Sequence[str], episodes_per_task: int, mix: dict, seed: int
) -> list[tuple[str, int, str]]:
    """(task, seed, defect) for every episode: each task's defect counts follow its fractions
    (largest remainder), order shuffled, deterministic for ``seed``. Episode seeds are
    ``DEMO_SEED_BASE + 10_000 * seed + i``, distinct per task index i."""
    rng = np.random.default_rng(int(seed))
    plan: list[tuple[str, int, str]] = []
    for task in tasks:
        if task not in TASKS:
            raise ValueError(f"unknown task {task!r}; known: {sorted(TASKS)}")
        if task not in mix:
            raise ValueError(f"no defect mix for task {task!r}")
        names = [d for d in defects.DEFECTS if mix[task].get(d, 0.0) > 0]
        exact = np.array([mix[task][d] for d in names]) * episodes_per_task
        counts = np.floor(exact).astype(int)
        for i in np.argsort(-(exact - counts), kind="stable")[: episodes_per_task - counts.sum()]:
            counts[i] += 1
        labels = [d for d, c in zip(names, counts, strict=True) for _ in range(c)]
        rng.shuffle(labels)
        base = DEMO_SEED_BASE + 10_000 * int(seed)
        plan.extend((task, base + i, d) for i, d in enumerate(labels))
    return plan


def generate(
    plan: Sequence[tuple[str, int, str]], sim: AlohaSim | None = None, path: str | None = None
) -> Iterator[ExpertEpisode]:
    """Run the planned episodes one by one on one shared sim, strengths from ``path``."""
    sim = sim or AlohaSim()
    for task, episode_seed, defect in plan:
        params = load_defect_params(path, task)[defect]
        yield run_expert(task, episode_seed, defect, sim, params)
