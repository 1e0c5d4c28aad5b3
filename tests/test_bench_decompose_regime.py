"""``bench decompose`` in the paper's regime: the pool from a recipe, each start point under
its own work directory, and the side-by-side table (hand-made inputs, no training)."""

from __future__ import annotations

import argparse

import pytest

from athena_ros.bench import decompose
from athena_ros.bench.decompose_regime import init_settings, label, side_by_side


def _settings(*argv: str) -> dict:
    parser = argparse.ArgumentParser()
    decompose.add_arguments(parser)
    return decompose.settings(parser.parse_args(list(argv)))


def test_a_recipe_gives_its_tasks_mix_and_harmful_kinds() -> None:
    from athena_ros.sim.recipes import load_recipe

    r = load_recipe("sim_pool_multitask.yaml")
    s = _settings("--recipe", r.path, "--demos", "12", "--dev-seeds", "100")
    assert s["tasks"] == r.tasks and len(s["tasks"]) >= 12
    assert s["harmful"] == list(r.harmful) and "blind" in s["harmful"]
    assert s["mix"] == r.path and s["demos"] == 12
    sub = _settings("--recipe", r.path, "--tasks", "lift_left", "transfer_cube")
    assert sub["tasks"] == ["lift_left", "transfer_cube"]
    with pytest.raises(SystemExit, match="not in"):
        _settings("--recipe", r.path, "--tasks", "lift_left_centre")  # a pretraining task
    with pytest.raises(SystemExit, match="evaluation seeds"):
        _settings("--recipe", r.path, "--dev-seeds", "5")


def test_a_legacy_run_keeps_jitter_and_its_own_work_directory() -> None:
    s = _settings("--dev-seeds", "100")
    assert "harmful" not in s and "recipe" not in s
    one = init_settings(s, None, None)
    assert one["work"] == s["work"] and one["init_path"] is None


def test_each_start_point_has_its_own_work_directory() -> None:
    s = _settings("--dev-seeds", "100", "--work", "w")
    scratch = init_settings(s, "scratch", None)
    assert scratch["work"] == "w/scratch" and scratch["init_path"] is None
    stored = init_settings(s, "base", None, resolve=False)  # a report reads the stored base
    assert stored["work"] == "w/base" and stored["init_path"] == "stored"
    assert label("config/pretrain.yaml") == "pretrain"
    assert label("/root/.cache/athena_ros/bases/6c364fb04fb84e8a") == "6c364fb04fb84e8a"


def _seed(spearman: float, success: float) -> dict:
    src = {"training seed": {"spearman": spearman}, "checkpoint": {"spearman": 0.9},
           "rollouts (two disjoint sets)": {"spearman": 0.8}}
    kinds = {"all": 0.7, "blind": 0.6}
    return {"sources": {"athena": src, "global": src},
            "regime": {"harmful": ["blind"], "rollout_success": success,
                       "kinds": {m: {"current": kinds, "seed ensemble": kinds}
                                 for m in ("athena", "global", "local")},
                       "offline": {k: kinds for k in ("jerk", "sparc", "outlier")}}}


def test_side_by_side_has_a_column_per_start_point_and_the_worst_seed() -> None:
    payloads = {"scratch": {"per_seed": {"100": _seed(0.2, 0.0), "101": _seed(0.4, 0.1)}},
                "base": {"per_seed": {"100": _seed(0.8, 0.3), "101": _seed(0.9, 0.5)}}}
    data, text = side_by_side(payloads)
    row = data["Spearman, two training seeds (ATHENA)"]
    assert row == {"scratch": [0.2, 0.4], "base": [0.8, 0.9]}
    assert "| scratch | base |" in text
    assert "0.85 (worst 0.80; 0.80 / 0.90)" in text
    assert data["AUC blind: offline jerk"]["base"] == [0.6, 0.6]
