"""``bench.ensembles`` on a tiny regime work directory: a tiny base, ``bench decompose``'s own
preparation (demos from the pool recipe, a fine-tune, rollouts, its score matrix), then two
last-layers heads trained, featurized and scored for real."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from athena_ros.bench import decompose, ensembles
from athena_ros.bench.decompose_regime import init_settings
from athena_ros.policy.base import build_base, load_recipe

RECIPE = {"name": "tiny", "corpus": {"tasks": ["lift_left_centre"], "episodes_per_task": 2,
                                     "seed": 903},
          "vocabulary": ["lift_left", "lift_left_centre", "lift_right"],
          "policy": {"preset": "tiny"}, "train": {"steps": 10, "batch_size": 16, "seed": 2}}


def _regime_seed_dir(tmp_path: Path) -> Path:
    """A fine-tuned ``bench decompose`` seed directory at the smoke test's sizes."""
    recipe = tmp_path / "recipe.yaml"
    recipe.write_text(yaml.safe_dump(RECIPE))
    base = build_base(load_recipe(recipe), tmp_path / "bases", progress=False)
    parser = argparse.ArgumentParser()
    decompose.add_arguments(parser)
    s = decompose.settings(parser.parse_args([
        "--tiny", "--recipe", "config/sim_pool_multitask.yaml", "--tasks", "lift_right",
        "lift_left", "--demos", "6", "--rollouts", "1", "--dev-seeds", "100",
        "--work", str(tmp_path / "work")]))
    s = init_settings(s, str(base.path), None)
    work = Path(s["work"])
    work.mkdir(parents=True)
    (work / "decompose_settings.json").write_text(json.dumps(s))
    seed_dir = work / "seed100"
    decompose.prepare(seed_dir, s, 100)
    decompose.score_matrices(seed_dir, s, "full", seed_dir / "ckpt" / "full", [0])
    return seed_dir


def _standardized_mean(members: list[np.ndarray], tasks: list[str]) -> np.ndarray:
    out = np.zeros((len(members), len(tasks)))
    t = np.array(tasks)
    for m, x in enumerate(members):
        for task in set(tasks):
            v = x[t == task]
            out[m, t == task] = (v - v.mean()) / v.std() if v.std() > 0 else 0.0
    return out.mean(axis=0)


@pytest.mark.slow
def test_heads_freeze_the_base_and_the_ensemble_is_the_standardized_mean(
        tmp_path: Path) -> None:
    seed_dir = _regime_seed_dir(tmp_path)
    s = json.loads((seed_dir.parent / "decompose_settings.json").read_text())
    result = ensembles.study(seed_dir, heads=2, steps=5)

    base = torch.load(Path(s["init_path"]) / "weights.pt", weights_only=True)
    patterns = ensembles.head_patterns(Path(s["init_path"]), "last")
    assert patterns == ("blocks.0.*", "out.*")  # the tiny preset has one block
    changed = []
    for k in range(2):
        head = torch.load(seed_dir / "ensembles" / "ckpt" / f"head{k}" / "weights.pt",
                          weights_only=True)
        assert head.keys() == base.keys()
        for name, value in base.items():
            if name.startswith(("blocks.0.", "out.")):
                changed.append(not torch.equal(head[name], value))
            else:  # frozen parameters and the normalization: the base's, bit for bit
                assert torch.equal(head[name], value), (k, name)
    assert any(changed)  # the head did train

    # a head's influence is over its trained layers only
    cfg = yaml.safe_load((seed_dir / "ensembles" / "influence_heads.yaml").read_text())
    assert cfg["projection"]["layers"] == ["blocks.0.film", "blocks.0.fc1", "blocks.0.fc2",
                                           "out"]
    with np.load(seed_dir / "ensembles" / "S" / "head0.npz") as z:
        assert z["s"].shape == np.load(seed_dir / "S" / "full_d0.npz")["s"].shape

    from athena_ros.bench.decompose_scores import _episodes

    demos, _ = _episodes(str(seed_dir / "data"))
    by_id = {d.episode_id: d for d in demos}
    with np.load(seed_dir / "S" / "full_d0.npz") as z:
        tasks = [by_id[str(i)].task for i in z["demo_ids"]]
    x = {n: np.array(v) for n, v in result["member_scores"].items()}
    assert set(x) == {"full", "head0", "head1"}
    opts = result["options"]
    assert list(opts) == ["one full fine-tune", "one head", "2 heads",
                          "full + 2 heads (exploratory)"]
    assert np.allclose(opts["one head"]["scores"], x["head0"])
    assert np.allclose(opts["2 heads"]["scores"],
                       _standardized_mean([x["head0"], x["head1"]], tasks))
    assert np.allclose(opts["full + 2 heads (exploratory)"]["scores"],
                       _standardized_mean([x["full"], x["head0"], x["head1"]], tasks))
    # the cost: a head trained 5 steps, its CPU seconds recorded; the total against one policy
    costs = result["member_costs"]
    assert all(c["train_cpu"] > 0 and c["influence_cpu"] > 0 for c in costs.values())
    assert opts["2 heads"]["cpu"] == pytest.approx(
        sum(costs[n]["train_cpu"] + costs[n]["influence_cpu"] for n in ("head0", "head1")))
    assert opts["one full fine-tune"]["vs_one"] == pytest.approx(1.0)
    text = ensembles.markdown([result])
    assert "| one full fine-tune | 1 |" in text and "| 2 heads | 2 |" in text


def _result(all_auc: dict[str, float]) -> dict:
    return {"options": {k: {"auc": {"all": v}} for k, v in all_auc.items()}}


def test_the_rule_asks_a_higher_mean_and_a_worst_seed_no_lower() -> None:
    results = [_result({"one full fine-tune": 0.60, "2 heads": 0.70, "4 heads": 0.50,
                        "full + 4 heads (exploratory)": 0.9}),
               _result({"one full fine-tune": 0.50, "2 heads": 0.52, "4 heads": 0.80,
                        "full + 4 heads (exploratory)": 0.9})]
    rule = ensembles.decide(results)
    assert rule["2 heads"]["passes"]  # mean 0.61 >= 0.57, worst 0.52 >= 0.50
    assert rule["2 heads"]["mean"] == pytest.approx(0.61)
    assert rule["4 heads"]["passes"]  # mean 0.65; worst 0.50, equal to the reference's: no lower
    assert not rule["one full fine-tune"]["passes"]
    assert not rule["full + 4 heads (exploratory)"]["passes"]  # not under the rule
    results[0]["options"]["4 heads"]["auc"]["all"] = 0.49  # a worse worst seed fails
    assert not ensembles.decide(results)["4 heads"]["passes"]


def _seed(seed: int, ref: float, heads: float) -> dict:
    costs = {"full": {"train_cpu": 30.0, "influence_cpu": 70.0},
             "head0": {"train_cpu": 20.0, "influence_cpu": 30.0},
             "head1": {"train_cpu": 20.0, "influence_cpu": 30.0}}
    return {"seed_dir": f"w/seed{seed}", "harmful": ["blind"], "member_costs": costs,
            "options": {"one full fine-tune": {"members": ["full"], "cpu": 100.0,
                                               "vs_one": 1.0,
                                               "auc": {"all": ref, "blind": ref}},
                        "2 heads": {"members": ["head0", "head1"], "cpu": 100.0,
                                    "vs_one": 1.0, "auc": {"all": heads, "blind": None}}},
            "spearman_heads": {"head0-head1": 0.9}, "heads_alone_auc": [0.5, 0.6]}


def test_merged_runs_make_one_table(tmp_path: Path, capsys) -> None:
    for seed, (ref, heads) in {100: (0.6, 0.7), 101: (0.5, 0.6)}.items():
        (tmp_path / f"{seed}.json").write_text(json.dumps({"results": [_seed(seed, ref, heads)]}))
    out = tmp_path / "merged.json"
    assert ensembles.main(["--merge", str(tmp_path / "100.json"), str(tmp_path / "101.json"),
                           "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "| 2 heads | 2 | 0.65 / 0.60 (0.70 / 0.60) | - | 20 | 30 | 100 | 1.00 | passes |" in text
    assert "| seed101 | 0.90 | 0.90 |" in text
    assert json.loads(out.read_text())["decision"]["2 heads"]["passes"]
