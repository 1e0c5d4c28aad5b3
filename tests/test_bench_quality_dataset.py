"""``bench quality --dataset DIR --truth FILE`` on a dataset that ``record-sim`` made in another
directory, and the refusal of bad ground-truth maps."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from athena_ros.cli import main
from athena_ros.episodes import load_episodes

TASKS = ["lift_right", "lift_left"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> tuple[Path, dict[str, str]]:
    bags = tmp_path_factory.mktemp("elsewhere") / "recorded"
    assert main(["record-sim", "--tasks", *TASKS, "--episodes", "4", "--out", str(bags),
                 "--mix", "config/sim_tasks.yaml", "--seed", "7"]) == 0
    demos, _ = load_episodes(bags)
    return bags, {d.episode_id: d.ground_truth["defect"] for d in demos}


def _args(bags: Path, truth: Path, tmp: Path) -> list[str]:
    return ["bench", "quality", "--tiny", "--jobs", "1", "--dataset", str(bags), "--truth",
            str(truth), "--work", str(tmp / "work"), "--out", str(tmp / "q.json"),
            "--results", str(tmp / "RESULTS.md")]


@pytest.mark.parametrize("edit, message", [
    (lambda m: {**m, "demo-nope-0001": "clean"}, "not demos of"),
    (lambda m: dict(list(m.items())[1:]), "missing from"),
    (lambda m: {k: "clean" for k in m}, "no demo harmful"),
    (lambda m: {**m, next(iter(m)): "wobbly"}, "unknown defect names"),
    (lambda m: list(m), "JSON object"),
])
def test_bad_truth_maps_are_refused(dataset, tmp_path, edit, message):
    bags, truth = dataset
    path = tmp_path / "truth.json"
    path.write_text(json.dumps(edit(truth)))
    with pytest.raises(SystemExit, match=message):
        main(_args(bags, path, tmp_path))
    assert not (tmp_path / "work").exists()  # refused before any work


@pytest.mark.slow
def test_the_protocol_runs_on_an_external_dataset(dataset, tmp_path):
    bags, truth = dataset
    assert "jitter" in truth.values()  # the benchmark's harmful defect (quality_defs.HARMFUL)
    before = sorted(p.name for p in bags.iterdir())
    path = tmp_path / "truth.json"
    path.write_text(json.dumps(truth))
    assert main([*_args(bags, path, tmp_path), "--signal-only", "--ablations", "as_given",
                 "balanced", "rollout_loss", "half_rollouts", "--methods", "athena",
                 "demo_score", "oracle"]) == 0
    q = json.loads((tmp_path / "q.json").read_text())
    assert q["settings"]["tasks"] == sorted(TASKS) and q["failed_jobs"] == 0
    assert json.loads((tmp_path / "work" / "seed0" / "truth.json").read_text()) == truth
    assert sorted(q["signal"]["methods"]) == ["athena", "demo_score", "oracle"]
    for cell in q["signal"]["methods"].values():
        assert all(0.0 <= cell[k] <= 1.0 for k in ("auc", "precision_0.5") if cell.get(k)
                   is not None)
    assert sorted(q["ablations"]) == ["as_given", "balanced", "half_rollouts", "rollout_loss"]
    for name, by_method in q["ablations"].items():
        row = by_method["athena"]["0"]
        assert row["rollouts"] == 4, name  # tiny: 2 per task, the floor of the half variant
        assert all(row[k] is None or 0.0 <= row[k] <= 1.0 for k in ("auc", "auc_resid"))
    # the config as given reproduces the benchmark's own ATHENA ranking
    assert (q["ablations"]["as_given"]["athena"]["0"]["auc"]
            == q["signal"]["per_seed"]["0"]["athena"]["auc"])
    assert "eval" not in {p.name for p in (tmp_path / "work" / "seed0").iterdir()}
    assert sorted(p.name for p in bags.iterdir()) == before  # the user's dataset untouched
