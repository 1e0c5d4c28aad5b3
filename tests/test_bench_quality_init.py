"""``bench quality --dataset DIR --truth FILE --init BASE``: the protocol in the fine-tuned
regime on a dataset recorded elsewhere, every policy starting from the pretrained base."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from athena_ros.cli import main
from athena_ros.episodes import load_episodes
from athena_ros.policy.base import build_base, load_recipe
from athena_ros.policy.checkpoint import read_config

TASKS = ["lift_right", "lift_left"]
RECIPE = {"name": "tiny", "corpus": {"tasks": ["lift_left_centre"], "episodes_per_task": 2,
                                     "seed": 903},
          "vocabulary": ["lift_left", "lift_left_centre", "lift_right"],
          "policy": {"preset": "tiny"}, "train": {"steps": 10, "batch_size": 16, "seed": 2}}


@pytest.mark.slow
def test_bench_quality_fine_tunes_every_policy_from_the_base(tmp_path: Path) -> None:
    bags = tmp_path / "elsewhere" / "recorded"
    assert main(["record-sim", "--tasks", *TASKS, "--episodes", "4", "--out", str(bags),
                 "--mix", "config/sim_tasks.yaml", "--seed", "7"]) == 0
    demos, _ = load_episodes(bags)
    truth = tmp_path / "truth.json"
    truth.write_text(json.dumps({d.episode_id: d.ground_truth["defect"] for d in demos}))
    recipe = tmp_path / "recipe.yaml"
    recipe.write_text(yaml.safe_dump(RECIPE))
    base = build_base(load_recipe(recipe), tmp_path / "bases", progress=False)
    work = tmp_path / "work"
    assert main(["bench", "quality", "--tiny", "--jobs", "1", "--dataset", str(bags), "--truth",
                 str(truth), "--init", str(base.path), "--work", str(work),
                 "--out", str(tmp_path / "q.json"), "--results", str(tmp_path / "RESULTS.md"),
                 "--methods", "athena", "random", "--rhos", "0.5"]) == 0
    q = json.loads((tmp_path / "q.json").read_text())
    assert q["failed_jobs"] == 0 and q["settings"]["init"] == str(base.path)
    checkpoints = [p.parent for p in (work / "seed0" / "ckpt").glob("*/config.json")]
    assert len(checkpoints) >= 2  # the full-data policy and the retrained subsets
    for ckpt in checkpoints:
        lineage = read_config(ckpt)["lineage"]
        assert lineage["base"] == base.key, ckpt
        assert lineage["steps_from_base"] == q["settings"]["steps"], ckpt
        assert read_config(ckpt)["policy"] == read_config(base.path)["policy"]
    # a work directory made from scratch is not resumed from a base
    with pytest.raises(SystemExit, match="init"):
        main(["bench", "quality", "--tiny", "--jobs", "1", "--dataset", str(bags), "--truth",
              str(truth), "--work", str(work), "--out", str(tmp_path / "q2.json"),
              "--results", str(tmp_path / "RESULTS.md"), "--methods", "athena", "random",
              "--rhos", "0.5"])


@pytest.mark.parametrize(("flags", "init"), [([], "scratch"), (["--quick"], "scratch"),
                                              (["--tiny"], "scratch"),
                                              (["--quick", "--init", "base"], "base")])
def test_every_mode_trains_from_scratch_unless_told(flags: list[str], init: str) -> None:
    """The start the development seeds chose (RESULTS.md, "`bench quality` fine-tuned from the
    base"); --init overrides it."""
    import argparse

    from athena_ros.bench import quality

    parser = argparse.ArgumentParser()
    quality.add_arguments(parser)
    assert quality.settings(parser.parse_args(flags))["init"] == init
