"""Bag-replay curation offline gives what the curator node publishes."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from athena_ros.cli import main as cli
from athena_ros.curation import baselines
from athena_ros.curation.job import CurationError, curate
from athena_ros.curation.methods import names as method_names
from athena_ros.episodes import facts as F
from athena_ros.episodes import write_episode
from athena_ros.episodes.labels import update_custom_data
from athena_ros.episodes.reader import list_episodes, load_episodes
from athena_ros.influence.config import InfluenceConfig
from athena_ros.policy.checkpoint import save_checkpoint
from athena_ros.policy.config import PRESETS, PolicyConfig
from athena_ros.policy.model import FlowMatchingPolicy
from tests.policy_helpers import synthetic_episode
from tests.ros_required import require

TASKS = ["lift_right", "lift_left"]


@pytest.fixture(scope="module")
def dataset(sim_dataset) -> tuple[Path, Path]:
    """Demos recorded in simulation, a tiny policy, and its labeled rollouts in one dataset."""
    return sim_dataset


def _flag_one_demo(bags: Path, into: Path) -> tuple[Path, str]:
    """A copy of ``bags`` in which the recorder flagged one demo (lost /action messages)."""
    copy = into / bags.name
    shutil.copytree(bags, copy)
    demo = sorted(i.episode_id for i in list_episodes(copy) if i.kind == F.KIND_DEMO)[0]
    update_custom_data(copy / demo, lambda c: {**c, F.KEY_LOST_ACTION: "3"})
    return copy, demo


# Small enough to keep sixteen curations fast, large enough to tell demos apart.
SMALL = ("projection: {k_in: 8, k_out: 8}\nfeaturize: {num_draws: 1}\n"
         "hessian: {rank: 8, oversampling: 4}\ncuration: {demo_score_epochs: 5}\n")


def _node_results(params: dict, methods: tuple[str, ...], log_dir: Path) -> dict[str, object]:
    """method -> CurationResult of a curator node asked for each of ``methods`` in turn."""
    import rclpy
    from athena_msgs.msg import CurationResult
    from athena_msgs.srv import Curate
    from rclpy.executors import SingleThreadedExecutor

    from athena_ros.nodes.common import LATCHED
    from tests.nodes_harness import NodeProcess, call, wait_for
    from tests.rosgraph import ros_context

    curator = NodeProcess("curator", log_dir, {**params, "curate_on_start": False})
    results: dict[str, object] = {}
    try:
        with ros_context() as context:
            node = rclpy.create_node("listener", context=context)
            node.create_subscription(CurationResult, "/athena/retained_demos",
                                     lambda m: results.setdefault(m.method, m), LATCHED)
            executor = SingleThreadedExecutor(context=context)
            executor.add_node(node)
            for method in methods:
                request = Curate.Request(dataset=params["dataset"], method=method, ratio=0.5)
                # the previous job may still be publishing its diagnostics: ask again
                wait_for(executor, lambda r=request: call(
                    node, executor, Curate, "/curator/curate", r).success,
                    f"curate {method} accepted", 60, [curator])
                wait_for(executor, lambda m=method: m in results, f"{method} result", 300,
                         [curator])
            executor.shutdown()
    finally:
        curator.stop()
    return results


def _atol(outcome: dict) -> float:
    """Scores summed in another order (two ranks against one process) agree to float32's
    precision of the largest score; a score near 0 from cancelling terms has no relative
    precision (CUPID-style: 2.3638e-05 against 2.3675e-05, beside scores of 0.15)."""
    return 1e-5 * max((abs(d["score"]) for d in outcome["demos"]), default=0.0) + 1e-12


@pytest.mark.slow
@pytest.mark.parametrize("exclude_flagged", [False, True])
def test_cli_node_and_torchrun_agree_on_every_method(dataset, tmp_path: Path, monkeypatch,
                                                      exclude_flagged: bool) -> None:
    """One request through every door: the CLI in one process, the curator node (every method
    as two torchrun ranks; with exclude_flagged an influence method and a baseline in the
    node's own process, and through the CLI's torchrun launcher)."""
    require("rclpy")
    monkeypatch.chdir(Path(__file__).resolve().parents[1])  # ranks run `-m athena_ros...`
    bags, ckpt = dataset
    flagged = None
    if exclude_flagged:
        bags, flagged = _flag_one_demo(bags, tmp_path / "bags")
    config = tmp_path / "small.yaml"
    config.write_text(SMALL)
    flag = ["--config", str(config)] + (["--exclude-flagged"] if exclude_flagged else [])
    methods = ("athena", "tss") if exclude_flagged else method_names()
    offline = {}
    for method in methods:
        out = tmp_path / "cli" / f"{method}.json"
        assert cli(["curate", "--bags", str(bags), "--checkpoint", str(ckpt), "--ratio", "0.5",
                    "--method", method, "--out", str(out), *flag]) == 0
        offline[method] = json.loads(out.read_text())
        assert len(offline[method]["demos"]) == 5 if exclude_flagged else 6
    if exclude_flagged:
        assert all(flagged not in {d["episode_id"] for d in r["demos"]} and
                   any(flagged in s and "flagged" in s for s in r["skipped"])
                   for r in offline.values())
    launcher = {} if exclude_flagged else {"launcher": "torchrun", "nproc": 2}
    live = _node_results({
        "bag_root": str(bags.parent), "dataset": bags.name, "checkpoint": str(ckpt),
        "influence_config": str(config), "exclude_flagged": exclude_flagged,
        "out": str(tmp_path / "node"), **launcher}, methods, tmp_path)
    ranks = {}
    if exclude_flagged:  # the torchrun path of the CLI, where the node ran in one process
        for method in methods:
            out = tmp_path / "ranks" / f"{method}.json"
            assert cli(["curate", "--bags", str(bags), "--checkpoint", str(ckpt), "--ratio",
                        "0.5", "--method", method, "--out", str(out), "--launcher", "torchrun",
                        "--nproc", "2", *flag]) == 0
            ranks[method] = json.loads(out.read_text())
    for method, expected in offline.items():
        got = live[method]
        assert [(d.episode_id, d.kept) for d in got.demos] == [
            (d["episode_id"], d["kept"]) for d in expected["demos"]], method
        assert [d.score for d in got.demos] == pytest.approx(
            [d["score"] for d in expected["demos"]], rel=1e-4, abs=_atol(expected)), method
        assert (got.checkpoint_id, got.rollouts_used, list(got.skipped)) == (
            expected["checkpoint_id"], expected["rollouts_used"], expected["skipped"]), method
        assert (tmp_path / "node" / f"curation_{method}.json").is_file()
    for method, got in ranks.items():
        assert [(d["episode_id"], d["kept"]) for d in got["demos"]] == [
            (d["episode_id"], d["kept"]) for d in offline[method]["demos"]], method
        assert [d["score"] for d in got["demos"]] == pytest.approx(
            [d["score"] for d in offline[method]["demos"]], rel=1e-4,
            abs=_atol(offline[method])), method
        assert got["skipped"] == offline[method]["skipped"]


def test_curate_refuses_without_enough_labeled_rollouts(dataset, tmp_path: Path, capsys) -> None:
    bags, ckpt = dataset
    code = cli(["curate", "--bags", str(bags), "--checkpoint", str(ckpt), "--ratio", "0.5",
                "--min-rollouts", "50", "--out", str(tmp_path / "r.json")])
    assert code == 1
    message = capsys.readouterr().out
    assert "4 of 4 rollouts are labeled, at least 50 needed" in message
    assert "athena-ros label" in message


def expected_baseline_kept(bags: Path) -> dict[str, list[str]]:
    """Which demos each App. B.3 baseline keeps at ratio 0.5, from the demos' own arrays:
    Oracle the shortest, TSS the highest mean frame score (gamma and aggregate of
    config/influence.yaml), Distillation the closest to the task mean, Random its seeded draw;
    ties go to the smaller id."""
    demos = sorted((e for e in load_episodes(bags)[0] if e.kind == "demo"),
                   key=lambda e: e.episode_id)
    cur = InfluenceConfig.from_yaml("config/influence.yaml").curation
    actions = [d.actions for d in demos]
    scores = {
        "oracle": [-len(a) for a in actions],
        "tss": baselines.tss_scores(actions, cur.tss_gamma, cur.tss_aggregate),
        "distillation": baselines.distillation_scores(actions, [d.task for d in demos],
                                                      cur.resample_length),
        "random": baselines.random_scores(len(demos), cur.seed),
    }
    keep = len(demos) - round(0.5 * len(demos))
    return {m: sorted(d.episode_id for _, d in sorted(zip(-np.asarray(s, float), demos,
                                                          strict=True),
                                                      key=lambda x: (x[0], x[1].episode_id))
                      [:keep]) for m, s in scores.items()}


def test_curate_baselines_and_bad_inputs(dataset, tmp_path: Path, capsys) -> None:
    bags, ckpt = dataset
    expected = expected_baseline_kept(bags)
    # the data tells the methods apart, so routing one to another cannot pass
    assert len({tuple(v) for v in expected.values()}) == len(expected), expected
    for method in ("random", "oracle", "tss", "distillation"):
        out = tmp_path / f"{method}.json"
        assert cli(["curate", "--bags", str(bags), "--method", method, "--ratio", "0.5",
                    "--out", str(out)]) == 0
        result = json.loads(out.read_text())
        kept = sorted(d["episode_id"] for d in result["demos"] if d["kept"])
        assert kept == expected[method], method
    empty = tmp_path / "empty"
    empty.mkdir()
    assert cli(["curate", "--bags", str(empty), "--method", "random"]) == 1
    assert "no readable demo episodes" in capsys.readouterr().out
    assert cli(["curate", "--bags", str(bags), "--checkpoint", str(tmp_path / "nope")]) == 1
    assert "weights.pt" in capsys.readouterr().out


def test_athena_outlier_is_athena_screened_by_the_outlier_score(dataset, tmp_path) -> None:
    """The screened ranking is ``min_rank`` of ATHENA's and the outlier score's, on one run."""
    from athena_ros.curation.outlier import outlier_scores
    from athena_ros.curation.screen import min_rank, task_ranks

    bags, ckpt = dataset
    (tmp_path / "small.yaml").write_text(SMALL)
    cfg = InfluenceConfig.from_yaml(tmp_path / "small.yaml")
    athena = curate(bags, "athena", 0.5, checkpoint=ckpt, config=cfg, cache_dir=tmp_path)
    screened = curate(bags, "athena_outlier", 0.5, checkpoint=ckpt, config=cfg,
                      cache_dir=tmp_path)
    demos = {d.episode_id: d for d in load_episodes(bags)[0]}
    ids = [d.episode_id for d in athena.demos]
    assert [d.episode_id for d in screened.demos] == ids and screened.featurized == 0
    tasks = [d.task for d in athena.demos]
    expected = min_rank([np.array([d.score for d in athena.demos]),
                         outlier_scores([demos[i].actions for i in ids], tasks)], tasks)
    np.testing.assert_allclose([d.score for d in screened.demos], expected)
    assert screened.rollouts_used == athena.rollouts_used > 0
    # the report's components say which screen put a demo low, beside ATHENA's MII terms
    outlier = outlier_scores([demos[i].actions for i in ids], tasks)
    for name, sc in (("athena_rank", [d.score for d in athena.demos]), ("outlier_rank", outlier)):
        np.testing.assert_allclose([d.components[name] for d in screened.demos],
                                   task_ranks(np.array(sc), tasks))
    assert all({"u_local", "u_cross"} <= set(d.components) for d in screened.demos)


def _policy_checkpoint(path: Path, tasks: tuple[str, ...]) -> Path:
    torch.manual_seed(0)
    model = FlowMatchingPolicy(PolicyConfig(tasks=tasks, **PRESETS["tiny"]))
    return save_checkpoint(path, model, {"step": 0})


def test_curate_refuses_a_checkpoint_of_other_tasks_or_observations(dataset, tmp_path) -> None:
    bags, _ = dataset
    other_tasks = _policy_checkpoint(tmp_path / "other_tasks", ("transfer_cube", "lift_left"))
    with pytest.raises(CurationError, match=r"trained on tasks \['lift_left', 'transfer_cube'\]"
                       r", the bags have \['lift_right'\]"):
        curate(bags, "athena", 0.5, checkpoint=other_tasks)
    # a dataset without the object pose the (default, 35-D) checkpoint observes
    for k, (kind, task) in enumerate([("demo", "lift_left"), ("demo", "lift_right"),
                                      ("rollout", "lift_left"), ("rollout", "lift_right")]):
        ep = synthetic_episode(task, k)
        write_episode(tmp_path / "bags", "no_pose", f"{kind}-{task}-{k}", kind=kind, task=task,
                      qpos=ep.qpos, qvel=ep.qvel, actions=ep.actions,
                      success=True if kind == "rollout" else None)
    with pytest.raises(CurationError, match=r"observes qpos\+qvel\+object_pose \(35-D\), the "
                       r"dataset provides qpos\+qvel \(28-D\).* has no object pose"):
        curate(tmp_path / "bags" / "no_pose", "global", 0.5,
               checkpoint=_policy_checkpoint(tmp_path / "ckpt", tuple(sorted(TASKS))))


@pytest.mark.slow
def test_curate_publish_reaches_a_live_subscriber(dataset, tmp_path: Path) -> None:
    """`athena-ros curate --publish` itself, in its own process, to a subscriber node."""
    require("rclpy")
    import rclpy
    from athena_msgs.msg import CurationResult
    from rclpy.executors import SingleThreadedExecutor

    from athena_ros.nodes.common import LATCHED
    from tests.rosgraph import ros_context, spin_until

    bags, _ = dataset
    out = tmp_path / "published.json"
    code = "import sys; from athena_ros.cli import main; sys.exit(main(sys.argv[1:]))"
    received: list[CurationResult] = []
    with ros_context() as context:
        node = rclpy.create_node("finetuner_stand_in", context=context)
        node.create_subscription(CurationResult, "/athena/retained_demos", received.append,
                                 LATCHED)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        proc = subprocess.Popen(
            [sys.executable, "-c", code, "curate", "--bags", str(bags), "--method", "oracle",
             "--ratio", "0.5", "--out", str(out), "--publish"],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            cwd=Path(__file__).resolve().parents[1])
        got = spin_until(executor, lambda: bool(received), 120)
        output, _ = proc.communicate(timeout=120)
        executor.shutdown()
    assert proc.returncode == 0 and got, output
    assert "published on /athena/retained_demos" in output
    offline = json.loads(out.read_text())
    msg = received[0]
    assert (msg.dataset, msg.method) == (offline["dataset"], "oracle")
    assert msg.ratio == pytest.approx(0.5)
    assert [(d.episode_id, d.kept) for d in msg.demos] == [
        (d["episode_id"], d["kept"]) for d in offline["demos"]]
    assert [d.score for d in msg.demos] == pytest.approx([d["score"] for d in offline["demos"]])
    assert sorted(d.episode_id for d in msg.demos if d.kept) == expected_baseline_kept(
        bags)["oracle"]
