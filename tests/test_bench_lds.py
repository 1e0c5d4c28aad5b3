"""``bench.lds``: the linear datamodeling score against hand-computed cases, the subsets, the
paired interval, and the subset retraining path at a tiny size (a tiny base fine-tuned on
each subset of recorded demos, real rollouts, every stage saved and resumed)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from athena_ros.bench.lds import bootstrap, draw_subsets, lds, predicted


def test_a_perfect_predictor_scores_one_and_its_negative_minus_one() -> None:
    rng = np.random.default_rng(0)
    measured = rng.normal(size=(12, 5))
    assert np.allclose(lds(measured, measured), 1.0)
    assert np.allclose(lds(-measured, measured), -1.0)
    assert np.allclose(lds(np.exp(measured), measured), 1.0)  # ranks only


def test_lds_is_the_spearman_per_test_example() -> None:
    # column 0: ranks 1 2 3 4 against 1 3 2 4 -> 1 - 6 * 2 / (4 * 15) = 0.8
    # column 1: 4 3 2 1 against 1 2 4 3 -> d = 3, 1, 2, 2: 1 - 6 * 18 / 60 = -0.8
    pred = np.array([[1.0, 4.0], [2.0, 3.0], [3.0, 2.0], [4.0, 1.0]])
    meas = np.array([[10.0, 1.0], [30.0, 2.0], [20.0, 4.0], [40.0, 3.0]])
    assert np.allclose(lds(pred, meas), [0.8, -0.8])
    flat = lds(np.ones((4, 1)), meas[:, :1])  # a constant prediction has no ranking
    assert np.isnan(flat).all()


def test_the_prediction_sums_the_subsets_attributions() -> None:
    s = np.array([[1.0, 2.0, 4.0], [-1.0, 0.0, 3.0]])  # (J = 2 rollouts, N = 3 demos)
    masks = np.array([[1, 0, 1], [0, 1, 0]])
    assert np.allclose(predicted(s, masks), [[5.0, 2.0], [2.0, 0.0]])


def test_subsets_have_alpha_of_the_pool_and_more_extend_the_same_list() -> None:
    few, more = draw_subsets(10, 3, 0.5, 7), draw_subsets(10, 5, 0.5, 7)
    assert more[:3] == few and len(more) == 5
    assert all(len(x) == 5 and len(set(x)) == 5 and x == sorted(x) for x in more)
    assert len({tuple(x) for x in more}) == 5
    assert draw_subsets(10, 3, 0.5, 8) != few


def test_the_paired_interval_is_of_the_difference() -> None:
    rng = np.random.default_rng(1)
    ref = rng.normal(size=40)
    same = bootstrap(ref, ref, n=200)
    assert same["mean"] == 0 and same["lo"] == 0 and same["hi"] == 0
    up = bootstrap(ref + 0.3, ref, n=200)
    assert up["mean"] == pytest.approx(0.3) and up["lo"] == pytest.approx(0.3)
    alone = bootstrap(ref, n=200)
    assert alone["lo"] < alone["mean"] < alone["hi"] and alone["n"] == 40


RECIPE = {"name": "tiny", "corpus": {"tasks": ["lift_left_centre"], "episodes_per_task": 2,
                                     "seed": 903},
          "vocabulary": ["lift_left", "lift_left_centre", "lift_right"],
          "policy": {"preset": "tiny"}, "train": {"steps": 10, "batch_size": 16, "seed": 2}}


@pytest.mark.slow
def test_each_subset_is_fine_tuned_from_the_base_on_its_demos_and_resumes(
        tmp_path: Path) -> None:
    from athena_ros.bench import lds as mod
    from athena_ros.bench.decompose_scores import _episodes
    from athena_ros.policy.base import build_base, load_recipe
    from athena_ros.policy.checkpoint import read_config
    from athena_ros.sim.record import record_dataset

    tasks = ["lift_right", "lift_left"]
    record_dataset(tmp_path / "src" / "data", tasks, 3, "config/sim_tasks.yaml", 7)
    recipe = tmp_path / "recipe.yaml"
    recipe.write_text(yaml.safe_dump(RECIPE))
    base = build_base(load_recipe(recipe), tmp_path / "bases", progress=False)
    work, out = tmp_path / "work", tmp_path / "lds.json"
    argv = ["--work", str(work), "--source", str(tmp_path / "src"), "--tasks", *tasks,
            "--init", str(base.path), "--subsets", "3", "--steps", "6", "--batch-size", "8",
            "--preset", "tiny", "--rollouts", "1", "--draws", "2", "--checkpoint-every", "3",
            "--ranks", "4", "--dampings", "0.1", "--bootstrap", "50", "--retest", "3",
            "--out", str(out)]
    from athena_ros.cli import main

    assert main(["bench", "lds", *argv]) == 0  # the verb
    result = json.loads(out.read_text())
    assert result["demos"] == 6 and result["rollouts"] == 2 and result["subsets"] == 3
    assert set(result["variants"]) == {"identity", "rta_r4_d0.1", "rta+compl_r4_d0.1",
                                       "same_task"}
    _, rollouts = _episodes(str(work / "data"))
    for k, sub in enumerate(draw_subsets(6, 3, 0.5, 0)):
        ckpt = work / "subsets" / f"k{k:03d}"
        cfg = read_config(ckpt)
        saved = json.loads((work / "losses" / f"k{k:03d}.json").read_text())
        assert sorted(cfg["episodes"]) == sorted(saved["demo_ids"]) and len(sub) == 3
        assert cfg["lineage"]["base"] == base.key and cfg["lineage"]["steps_from_base"] == 6
        again = mod.rollout_losses(ckpt, rollouts, 2, 0)  # fixed draws: the same number
        assert np.allclose(again, saved["loss"]) and (again > 0).all()
    # the retest: the same demos, another training seed, another output
    retest = read_config(work / "subsets" / "k000_seed1")
    assert retest["episodes"] == read_config(work / "subsets" / "k000")["episodes"]
    assert retest["train"]["seed"] != read_config(work / "subsets" / "k000")["train"]["seed"]
    assert result["retest"]["subsets"] == 3
    assert np.isfinite(result["retest"]["seed_over_subset_variance"])
    full = mod.rollout_losses(work / "ckpt" / "full", rollouts, 2, 0)
    assert not np.allclose(full, again)  # another training set, another output
    # a killed run resumes: a missing subset is retrained alone, the others are kept
    stamp = (work / "losses" / "k000.json").stat().st_mtime_ns
    (work / "losses" / "k002.json").unlink()
    assert mod.main([*argv, "--subsets", "3"]) == 0
    assert (work / "losses" / "k000.json").stat().st_mtime_ns == stamp
    assert (work / "losses" / "k002.json").exists()
    with pytest.raises(SystemExit, match="other settings"):
        mod.main([*argv, "--steps", "7"])


def test_the_table_applies_the_rule() -> None:
    from athena_ros.bench.curvature import SHIPPED
    from athena_ros.bench.lds import markdown

    def b(mean: float, lo: float, hi: float) -> dict:
        return {"mean": mean, "lo": lo, "hi": hi, "n": 40}

    result = {"variants": {
        SHIPPED: {"lds": b(0.2, 0.1, 0.3)},
        "identity": {"lds": b(0.3, 0.2, 0.4), "vs_shipped": b(0.1, 0.02, 0.18)},
        "rta_r32_d0.1": {"lds": b(0.3, 0.2, 0.4), "vs_shipped": b(0.1, -0.01, 0.2)},
        "rta_r512_d0.1": {"lds": b(0.24, 0.2, 0.3), "vs_shipped": b(0.04, 0.01, 0.07)},
        "same_task": {"lds": b(0.5, 0.4, 0.6), "vs_shipped": b(0.3, 0.2, 0.4)}}}
    lines = markdown(result).splitlines()
    assert lines[2].startswith(f"| {SHIPPED} (shipped) | 0.200 [0.100, 0.300] | - | - |")
    assert lines[3].endswith("| +0.100 [+0.020, +0.180] | yes |")
    assert lines[4].endswith("| no |") and lines[5].endswith("| no |")  # CI, margin
    assert lines[6].endswith("| - |")  # the reference is no candidate
