"""``bench quality --dataset DIR --truth FILE`` on a dataset that ``record-sim`` made in another
directory, and the refusal of bad ground-truth maps."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from athena_ros.bench.quality_curations import reselect
from athena_ros.cli import main
from athena_ros.curation.job import CurationOutcome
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


@pytest.mark.parametrize("edit, harmful, message", [
    (lambda m: {**m, "demo-nope-0001": "clean"}, [], "not demos of"),
    (lambda m: dict(list(m.items())[1:]), [], "missing from"),
    (lambda m: {k: "clean" for k in m}, [], r"--harmful jitter: not a defect name of .*"
                                            r"\(it has clean\)"),
    (lambda m: {k: "ok" if d == "clean" else "bad" for k, d in m.items()},
     ["--harmful", "bad", "wobbly"], "--harmful wobbly: not a defect name"),
    (lambda m: {k: "bad" for k in m}, ["--harmful", "bad"], "every demo harmful"),
    (lambda m: list(m), [], "JSON object"),
])
def test_bad_truth_maps_are_refused(dataset, tmp_path, edit, harmful, message):
    bags, truth = dataset
    path = tmp_path / "truth.json"
    path.write_text(json.dumps(edit(truth)))
    with pytest.raises(SystemExit, match=message):
        main([*_args(bags, path, tmp_path), *harmful])
    assert not (tmp_path / "work").exists()  # refused before any work


def test_harmful_names_of_a_simulated_mix_must_be_simulator_defects(tmp_path):
    with pytest.raises(SystemExit, match="--harmful wobbly: not simulator defects"):
        main(["bench", "quality", "--tiny", "--harmful", "jitter", "wobbly", "--work",
              str(tmp_path / "work"), "--out", str(tmp_path / "q.json")])
    assert not (tmp_path / "work").exists()


#: the simulator's defect names -> a user's own names for them
OWN_NAMES = {"clean": "fine", "jitter": "shaky_leader", "hesitation": "slow", "sloppy": "offgrasp",
             "mode_mix": "other_way"}


@pytest.mark.slow
def test_a_dataset_with_its_own_defect_names(dataset, tmp_path, monkeypatch):
    """Any names, --harmful saying which; the tables go to --out and OUT.md, never RESULTS.md
    (the run starts in a directory that has one, as from a checkout)."""
    bags, truth = dataset
    own = {k: OWN_NAMES[d] for k, d in truth.items()}
    path = tmp_path / "truth.json"
    path.write_text(json.dumps(own))
    checkout = tmp_path / "checkout"
    checkout.mkdir()
    (checkout / "RESULTS.md").write_text("# results\n\n## Curation quality in simulation\n\nx\n")
    monkeypatch.chdir(checkout)
    out = tmp_path / "mine" / "q.json"
    assert main(["bench", "quality", "--tiny", "--jobs", "1", "--dataset", str(bags), "--truth",
                 str(path), "--harmful", "shaky_leader", "offgrasp", "--work", str(tmp_path / "w"),
                 "--out", str(out), "--signal-only", "--methods", "jerk", "outlier",
                 "oracle", "random", "--influence",
                 str(Path(__file__).parents[1] / "config" / "influence.yaml")]) == 0
    assert (checkout / "RESULTS.md").read_text().endswith("\n\nx\n")  # untouched
    q = json.loads(out.read_text())
    assert q["settings"]["harmful"] == ["shaky_leader", "offgrasp"]
    share = sum(d in ("shaky_leader", "offgrasp") for d in own.values()) / len(own)
    assert q["signal"]["harmful_share"] == pytest.approx(share)
    by_defect = q["methods"]["jerk"]["0.5"]["removed_fraction_by_defect"]
    assert set(by_defect) == set(own.values())
    assert by_defect["shaky_leader"] == 1.0  # the noisy labels are the jerkiest demos
    report = (tmp_path / "mine" / "q.md").read_text()
    assert "shaky_leader" in report and "removed offgrasp" in report and str(bags) in report


@pytest.mark.slow
def test_the_protocol_runs_on_an_external_dataset(dataset, tmp_path):
    bags, truth = dataset
    assert "jitter" in truth.values()  # the benchmark's harmful defect (quality_defs.HARMFUL)
    before = sorted(p.name for p in bags.iterdir())
    path = tmp_path / "truth.json"
    path.write_text(json.dumps(truth))
    assert main([*_args(bags, path, tmp_path), "--signal-only", "--ablations", "as_given",
                 "balanced", "rollout_loss", "half_rollouts", "checkpoints3", "seeds2",
                 "seeds3", "screened_policy", "--methods", "athena", "demo_score", "oracle",
                 "athena_outlier"]) == 0
    q = json.loads((tmp_path / "q.json").read_text())
    assert q["settings"]["tasks"] == sorted(TASKS) and q["failed_jobs"] == 0
    assert json.loads((tmp_path / "work" / "seed0" / "truth.json").read_text()) == truth
    assert sorted(q["signal"]["methods"]) == ["athena", "athena_outlier", "demo_score", "oracle"]
    for cell in q["signal"]["methods"].values():
        assert all(0.0 <= cell[k] <= 1.0 for k in ("auc", "precision_0.5") if cell.get(k)
                   is not None)
    assert sorted(q["ablations"]) == ["as_given", "balanced", "checkpoints3", "half_rollouts",
                                      "rollout_loss", "screened_policy", "seeds2", "seeds3"]
    # the curation policy kept its last 3 checkpoints (tiny: 30 steps, every 10) for the
    # checkpoint ensemble
    kept = sorted(p.name for p in (tmp_path / "work" / "seed0" / "ckpt" / "full" / "history"
                                   ).iterdir())
    assert kept == ["step_000010", "step_000020", "step_000030"]
    for k in (2, 3):  # the seed ensembles' members: training seeds 1 and 2 (dataset seed 0)
        twin = tmp_path / "work" / "seed0" / "ckpt" / f"full_seed{k}" / "config.json"
        assert json.loads(twin.read_text())["train"]["seed"] == k - 1
    # the second stage's policy learned from exactly the demos the screened ranking keeps at
    # its pre-registered rho, and rolled out on the first policy's rollout seeds
    seed0 = tmp_path / "work" / "seed0"
    screened = reselect(CurationOutcome.from_dict(json.loads(
        (seed0 / "curation" / "athena_outlier_0.5.json").read_text())), 0.3)
    stage2 = json.loads((seed0 / "ckpt" / "screened_0.3" / "config.json").read_text())
    assert sorted(stage2["episodes"]) == sorted(d.episode_id for d in screened.demos if d.kept)
    assert len(stage2["episodes"]) < len(screened.demos)
    assert (json.loads((seed0 / "screened_rollouts.json").read_text())["seed"]
            == json.loads((seed0 / "rollouts.json").read_text())["seed"])
    for name, by_method in q["ablations"].items():
        row = by_method["athena"]["0"]
        assert row["rollouts"] == 4, name  # tiny: 2 per task, the floor of the half variant
        assert all(row[k] is None or 0.0 <= row[k] <= 1.0 for k in ("auc", "auc_resid"))
    # the config as given reproduces the benchmark's own rankings, the screened one included
    for method in ("athena", "athena_outlier"):
        assert (q["ablations"]["as_given"][method]["0"]["auc"]
                == q["signal"]["per_seed"]["0"][method]["auc"])
    assert "eval" not in {p.name for p in (tmp_path / "work" / "seed0").iterdir()}
    assert sorted(p.name for p in bags.iterdir()) == before  # the user's dataset untouched
