"""The many-task simulator: task families, experts at their stated rates, defects on the new
tasks, the benchmark pool and pretraining recipes (disjoint), recording them, and sim/'s
import graph (no cycle)."""

from __future__ import annotations

import ast
import json
import math
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported

import numpy as np
import pytest

from athena_ros.cli import main
from athena_ros.sim import DEFECTS, TASKS, AlohaSim, run_expert
from athena_ros.sim.dataset import load_defect_params
from athena_ros.sim.local_defects import LOCAL_DEFECTS
from athena_ros.sim.recipes import (
    POOL,
    PRETRAIN,
    EpisodeSpec,
    corpus_specs,
    generate_corpus,
    load_recipe,
    recipe_path,
    task_families,
)
from athena_ros.sim.tasks import FAMILIES, ORIGINAL_TASKS, instance_key

SIM_DIR = Path(__file__).resolve().parents[1] / "athena_ros" / "sim"
POOL_PATH = recipe_path(POOL)
SEEDS = range(10)  # seeds per task for the stated rate: deterministic, ~0.5 s a task


@pytest.fixture(scope="module")
def sim() -> AlohaSim:
    return AlohaSim()


@pytest.fixture(scope="module")
def pool():
    return load_recipe(POOL)


@pytest.fixture(scope="module")
def pretrain():
    return load_recipe(PRETRAIN)


def test_families_overlap_in_skills():
    """At least 12 tasks in the three families; every family has tasks for both arms (the
    same pick skill on each side) and several variants."""
    families = task_families()
    assert set(families) == set(FAMILIES) and len(TASKS) >= 12
    for family, names in families.items():
        assert len(names) >= 4, family
        assert {TASKS[n].arm for n in names} == {"left", "right"}, family
    variants = [json.dumps(TASKS[n].variant(), sort_keys=True) for n in TASKS]
    assert len(set(variants)) == len(TASKS)  # no two names for one variant
    descriptors = np.stack([TASKS[n].descriptor() for n in TASKS])
    assert len(np.unique(descriptors, axis=0)) == len(TASKS)


def _stated_rates() -> dict[str, float]:
    rates: dict[str, float] = {}
    for recipe in (POOL, PRETRAIN):
        rates.update(load_recipe(recipe).expert_success)
    return rates


def test_every_new_task_has_a_stated_rate():
    new = set(TASKS) - set(ORIGINAL_TASKS)
    assert new <= set(_stated_rates()), sorted(new - set(_stated_rates()))


@pytest.mark.parametrize("task", sorted(set(TASKS) - set(ORIGINAL_TASKS)))
def test_new_expert_succeeds_at_its_stated_rate(sim, task):
    rate = _stated_rates()[task]
    results = [run_expert(task, s, sim=sim) for s in SEEDS]
    ok = sum(e.success for e in results)
    assert ok >= math.ceil(rate * len(SEEDS)), (
        f"{task}: {ok}/{len(SEEDS)} below the stated {rate:.0%}; failed seeds "
        f"{[e.seed for e in results if not e.success]}")
    assert all(len(e) <= TASKS[task].max_steps for e in results)


def test_no_new_task_succeeds_at_reset(sim):
    """The cube never starts on a place target, lifted or held."""
    for task in TASKS:
        for seed in range(5):
            sim.reset(task, seed)
            assert not sim.success(), (task, seed)


def test_target_marker_follows_the_task(sim):
    sim.reset("place_left_to_right", 0)
    np.testing.assert_allclose(sim.target_pos[:2], TASKS["place_left_to_right"].target_xy)
    sim.reset("place_on_target", 0)  # the original task's marker is where it always was
    np.testing.assert_allclose(sim.target_pos[:2], (-0.05, 0.5))


# one task of each family and arm beyond the original four
DEFECT_TASKS = ("lift_left_high", "place_left_to_right", "transfer_left_to_right",
                "transfer_cube_low")


@pytest.mark.parametrize("task", DEFECT_TASKS)
def test_defects_change_the_outcome_as_designed(sim, task):
    """With the pool's strengths: jitter, hesitation and mode_mix still succeed (jitter with
    other labels, hesitation longer, mode_mix by another motion); blind and drop fail in
    closed loop."""
    params = load_defect_params(POOL_PATH, task)
    seed = 3
    clean = run_expert(task, seed, "clean", sim, params["clean"])
    jitter = run_expert(task, seed, "jitter", sim, params["jitter"])
    slow = run_expert(task, seed, "hesitation", sim, params["hesitation"])
    mode = run_expert(task, seed, "mode_mix", sim, params["mode_mix"])
    assert clean.success and jitter.success and slow.success and mode.success
    np.testing.assert_array_equal(jitter.executed, clean.actions)
    assert np.abs(jitter.actions - clean.actions).max() > 0.02
    assert len(slow) > len(clean)
    n = min(len(mode), len(clean))
    assert np.abs(mode.actions[:n] - clean.actions[:n]).max() > 0.05
    for defect in ("blind", "drop"):
        outcomes = [run_expert(task, s, defect, sim, params[defect]).success for s in range(6)]
        assert sum(outcomes) <= 1, (defect, outcomes)
    for e in (clean, jitter, slow, mode):
        assert json.loads(json.dumps(e.ground_truth)) == e.ground_truth


def test_sloppy_often_fails_on_new_tasks(sim):
    results = [run_expert(t, s, "sloppy", sim, load_defect_params(POOL_PATH, t)["sloppy"]).success
               for t in DEFECT_TASKS for s in range(3)]
    assert sum(results) < len(results) // 2


def _grasp_points(sim, task: str, defect: str, params: dict, seeds) -> np.ndarray:
    """The joint targets (14,) at the end of the descent (the grasp), per seed."""
    out = []
    for s in seeds:
        e = run_expert(task, s, defect, sim, params[defect])
        out.append(e.actions[10 + 35 + 25 - 1])  # open, approach, descend segments
    return np.array(out)


def test_pool_blind_actions_are_distributed_like_clean(sim):
    """Blind's remembered point covers the cube range, so its grasp targets spread like the
    clean demos' (the old centre-only blind is far narrower): only a rollout tells them apart.
    """
    task = "lift_right_high"
    params = load_defect_params(POOL_PATH, task)
    seeds = range(100, 112)
    clean = _grasp_points(sim, task, "clean", params, seeds)
    blind = _grasp_points(sim, task, "blind", params, seeds)
    arm = slice(7, 13)
    ratio = blind[:, arm].std(axis=0).sum() / clean[:, arm].std(axis=0).sum()
    assert 0.5 < ratio < 2.0, ratio
    narrow = {**params, "blind": {"spread": 0.01}}
    centre = _grasp_points(sim, task, "blind", narrow, seeds)
    assert centre[:, arm].std(axis=0).sum() < 0.25 * clean[:, arm].std(axis=0).sum()
    # the remembered points themselves span the range
    offsets = np.array([run_expert(task, s, "blind", sim, params["blind"])
                        .ground_truth["memorized_offset"] for s in seeds])
    assert np.ptp(offsets[:, 0]) > 0.1 and np.ptp(offsets[:, 1]) > 0.1


def test_pool_recipe(pool):
    """>= 12 tasks x >= 80 demos, all three families, 30-40% harmful, every defect kind,
    blind spread over the whole cube range of every task."""
    plan = pool.plan()
    assert pool.kind == "pool" and len(pool.tasks) >= 12 and pool.episodes_per_task >= 80
    assert len(plan) >= 1000 and len({s.instance for s in plan}) == len(plan)
    assert set(task_families(pool.tasks)) == set(FAMILIES)
    assert 0.3 <= pool.harmful_share() <= 0.4
    assert "blind" in pool.harmful
    # every kind but those local in time (config/sim_pool_segments.yaml's, fraction 0 here)
    assert {s.defect for s in plan} == set(DEFECTS) - set(LOCAL_DEFECTS)
    for task in pool.tasks:
        assert load_defect_params(pool.path, task)["blind"]["range_fraction"] == 1.0
    assert pool.plan() == plan  # deterministic
    assert load_defect_params(pool.path, "transfer_cube_low")["jitter"]["std"] == 0.01


def test_pretrain_corpus_is_disjoint_from_the_pool(pool, pretrain):
    """No task, no variant and no task instance in common; clean demos only; all families."""
    assert pretrain.kind == "pretrain" and pretrain.only_successful
    assert not set(pool.tasks) & set(pretrain.tasks)
    variants = {t: json.dumps(TASKS[t].variant(), sort_keys=True) for t in TASKS}
    assert not {variants[t] for t in pool.tasks} & {variants[t] for t in pretrain.tasks}
    assert not pool.instances() & pretrain.instances()
    specs = list(corpus_specs())
    assert specs == pretrain.plan() and all(isinstance(s, EpisodeSpec) for s in specs)
    assert {s.defect for s in specs} == {"clean"} and pretrain.harmful_share() == 0
    assert set(task_families(pretrain.tasks)) == set(FAMILIES)
    assert len(specs) >= 1000


def test_instance_key_names_task_variant_and_seed():
    key = json.loads(instance_key("place_left_to_right", 7))
    assert key[0] == "place_left_to_right" and key[2] == 7
    assert key[1]["target_xy"] == [0.15, 0.5] and key[1]["arm"] == "left"
    assert instance_key("lift_right", 1) != instance_key("lift_right_high", 1)


def test_generate_corpus_runs_without_ros(sim):
    episodes = list(generate_corpus(PRETRAIN, sim, limit=3))
    specs = list(corpus_specs())[:3]
    assert [(e.task, e.seed, e.defect) for e in episodes] == [tuple(s) for s in specs]
    assert all(e.success and e.ground_truth["defect"] == "clean" for e in episodes)


def test_record_a_tiny_recipe(tmp_path):
    """record-sim --recipe writes the recipe's episodes as a dataset; a failing expert episode
    is left out where the recipe says only_successful (blind on purpose here)."""
    from athena_ros.episodes import list_episodes

    recipe = tmp_path / "tiny.yaml"
    recipe.write_text(
        "kind: pretrain\nseed: 5\nepisodes_per_task: 2\nonly_successful: true\n"
        "tasks:\n  lift_right_far: {clean: 1.0}\n  place_left_to_far: {blind: 1.0}\n"
        "defect_params: {blind: {range_fraction: 1.0}}\n")
    out = tmp_path / "tiny"
    assert main(["record-sim", "--recipe", str(recipe), "--out", str(out)]) == 0
    ids = sorted(i.episode_id for i in list_episodes(out) if i.ok)
    assert ids == ["demo-lift_right_far-0000", "demo-lift_right_far-0001"]
    bad = tmp_path / "bad.yaml"
    bad.write_text("kind: pool\ntasks:\n  lift_right: {clean: 1.0}\n")
    assert main(["record-sim", "--recipe", str(bad), "--out", str(out)]) == 2


def test_experts_verb_checks_a_recipe(tmp_path, capsys):
    out = tmp_path / "experts.json"
    assert main(["experts", "--recipe", PRETRAIN, "--family", "transfer", "--seeds", "2",
                 "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert set(result["tasks"]) == set(task_families(load_recipe(PRETRAIN).tasks)["transfer"])
    assert all(r["stated_rate"] == 0.9 and r["meets_stated"] for r in result["tasks"].values())
    assert "transfer_cube_high" in capsys.readouterr().out


def _sim_import_graph() -> dict[str, set[str]]:
    """module -> the sim modules it imports (lazy and TYPE_CHECKING imports included), read
    from the source; ``from athena_ros.sim import NAME`` resolves a lazily exported name to
    the module ``__init__._EXPORTS`` takes it from."""
    modules = {p.stem for p in SIM_DIR.glob("*.py") if p.stem != "__init__"}
    init = ast.parse((SIM_DIR / "__init__.py").read_text())
    exports: dict[str, str] = {}
    for node in ast.walk(init):
        if isinstance(node, ast.Assign) and getattr(node.targets[0], "id", "") == "_EXPORTS":
            exports = ast.literal_eval(node.value)
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for module in modules:
        tree = ast.parse((SIM_DIR / f"{module}.py").read_text())
        for node in ast.walk(tree):
            names: list[str] = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:  # relative: from .x import y / from . import x
                    base = "athena_ros.sim" + (f".{base}" if base else "")
                names = [f"{base}.{a.name}" for a in node.names] + [base]
            for name in names:
                parts = name.split(".")
                if parts[:2] != ["athena_ros", "sim"] or len(parts) < 3:
                    continue
                target = parts[2] if parts[2] in modules else exports.get(parts[2])
                if target and target != module:
                    graph[module].add(target)
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """A cycle of the import graph as a path of modules (first == last), or None."""
    state = dict.fromkeys(graph, 0)  # 0 new, 1 on the current path, 2 done

    def visit(module: str, path: list[str]) -> list[str] | None:
        state[module] = 1
        for nxt in sorted(graph[module]):
            if state[nxt] == 1:
                return [*path, module, nxt]
            if state[nxt] == 0 and (found := visit(nxt, [*path, module])):
                return found
        state[module] = 2
        return None

    for module in sorted(graph):
        if state[module] == 0 and (found := visit(module, [])):
            return found
    return None


def test_sim_has_no_import_cycle():
    graph = _sim_import_graph()
    assert graph["experts"] >= {"env", "tasks"} and "env" in graph["dataset"]  # it reads
    assert find_cycle(graph) is None, " -> ".join(find_cycle(graph) or [])


def test_cycle_check_can_fail(tmp_path, monkeypatch):
    """The check finds a planted cycle: tasks importing env under TYPE_CHECKING, as before."""
    planted = tmp_path / "sim"
    planted.mkdir()
    for p in SIM_DIR.glob("*.py"):
        (planted / p.name).write_text(p.read_text())
    tasks = planted / "tasks.py"
    tasks.write_text(tasks.read_text() + "\nif TYPE_CHECKING:\n"
                     "    from athena_ros.sim.env import AlohaSim\n")
    monkeypatch.setattr(sys.modules[__name__], "SIM_DIR", planted)
    cycle = find_cycle(_sim_import_graph())
    assert cycle is not None and {"tasks", "env"} <= set(cycle)


def test_every_task_runs_every_defect(sim):
    """All 23 tasks (pool strengths, seed 0): the kinds that keep the task succeed, drop
    always fails, blind nearly always (it succeeds only where the cube lies by chance near
    the remembered point)."""
    failed: dict[str, list[str]] = {d: [] for d in DEFECTS}
    for task in TASKS:
        params = load_defect_params(POOL_PATH, task)
        for defect in DEFECTS:
            e = run_expert(task, 0, defect, sim, params[defect])
            assert e.ground_truth["defect"] == defect and len(e) <= TASKS[task].max_steps
            if not e.success:
                failed[defect].append(task)
    for defect in ("clean", "jitter", "hesitation", "mode_mix", *LOCAL_DEFECTS):
        assert not failed[defect], (defect, failed[defect])
    assert sorted(failed["drop"]) == sorted(TASKS)
    assert len(failed["blind"]) >= len(TASKS) - 2, failed["blind"]
