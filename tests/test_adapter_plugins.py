"""Bring your own policy. A diffusion policy with a Conv1d U-Net, written in
the test suite (tests/plugins/diffusion_unet.py), is curated end to end through `--adapter`,
an `athena_ros.adapters` entry point and the curator node's `adapter` parameter."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from athena_ros.cli import main as cli
from athena_ros.episodes.mapping import load_mapping
from athena_ros.episodes.reader import load_episodes
from athena_ros.influence.plugins import GROUP, PluginError, load_adapter, registered
from tests.plugins import diffusion_unet
from tests.ros_required import require

REPO = Path(__file__).resolve().parents[1]
PLUGIN = "tests.plugins.diffusion_unet:make_adapter"


@pytest.fixture(scope="module")
def lab(tmp_path_factory) -> dict[str, Path]:
    """Interbotix-layout bags from another tool, tagged; a U-Net trained on the demos by the
    user's own script; a small influence config."""
    root = tmp_path_factory.mktemp("byo")
    bags = root / "lab_day4"
    bags.mkdir()
    script = REPO / "tests" / "scripts" / "write_interbotix_bags.py"
    subprocess.run([sys.executable, str(script), str(bags), "7"], check=True, timeout=120)
    eps = sorted(p for p in bags.iterdir() if p.is_dir())
    assert cli(["tag", *map(str, eps[:4]), "--task", "transfer_cube"]) == 0
    for path, label in zip(eps[4:], ("success", "failure", "success"), strict=True):
        assert cli(["tag", str(path), "--task", "transfer_cube", "--kind", "rollout",
                    "--label", label]) == 0
    demos, bad = load_episodes(bags, kind="demo", mapping=load_mapping("interbotix_aloha"))
    assert not bad and len(demos) == 4
    ckpt = diffusion_unet.train(demos, root / "unet_ckpt", steps=40)
    config = root / "influence.yaml"
    config.write_text(yaml.safe_dump({
        "projection": {"k_in": 6, "k_out": 6},
        "featurize": {"num_draws": 2, "batch_size": 32},
        "store": {"root": str(root / "features")},
        "hessian": {"rank": 16, "oversampling": 4},
    }))
    return {"bags": bags, "ckpt": ckpt, "config": config, "root": root}


def _curate(lab: dict[str, Path], adapter: str, out: Path, *extra: str) -> int:
    return cli(["curate", "--bags", str(lab["bags"]), "--mapping", "interbotix_aloha",
                "--checkpoint", str(lab["ckpt"]), "--adapter", adapter, "--method", "athena",
                "--ratio", "0.25", "--config", str(lab["config"]), "--out", str(out), *extra])


def test_plugin_policy_is_curated_end_to_end(lab, tmp_path: Path) -> None:
    out = tmp_path / "athena.json"
    assert _curate(lab, PLUGIN, out) == 0
    result = json.loads(out.read_text())
    assert result["rollouts_used"] == 3 and not result["skipped"]
    assert result["tasks"] == {"transfer_cube": {"total": 4, "kept": 3}}
    scores = np.array([d["score"] for d in result["demos"]])
    assert np.isfinite(scores).all() and np.ptp(scores) > 0
    # Deterministic: a second run with a fresh feature store gives the same scores.
    cfg = yaml.safe_load(lab["config"].read_text())
    cfg["store"]["root"] = str(tmp_path / "fresh_features")
    fresh = tmp_path / "fresh.yaml"
    fresh.write_text(yaml.safe_dump(cfg))
    again = tmp_path / "again.json"
    assert cli(["curate", "--bags", str(lab["bags"]), "--mapping", "interbotix_aloha",
                "--checkpoint", str(lab["ckpt"]), "--adapter", PLUGIN, "--method", "athena",
                "--ratio", "0.25", "--config", str(fresh), "--out", str(again)]) == 0
    assert json.loads(again.read_text())["demos"] == result["demos"]
    # The checkpoint id is the plug-in checkpoint's content hash (it has no weights.pt).
    assert len(result["checkpoint_id"]) == 16


def test_scores_are_the_plugin_models_influence(lab) -> None:
    """The plug-in's scores change when its weights change: they come from its gradients."""
    from athena_ros.curation.job import curate
    from athena_ros.influence.config import InfluenceConfig

    cfg = InfluenceConfig.from_yaml(lab["config"])
    mapping = load_mapping("interbotix_aloha")
    base = curate(lab["bags"], "athena", 0.25, lab["ckpt"], cfg, 2, mapping, adapter=PLUGIN)
    other = diffusion_unet.train(
        load_episodes(lab["bags"], kind="demo", mapping=mapping)[0],
        lab["root"] / "unet_other", steps=40, seed=1)
    moved = curate(lab["bags"], "athena", 0.25, other, cfg, 2, mapping, adapter=PLUGIN)
    assert base.checkpoint_id != moved.checkpoint_id
    assert [d.score for d in base.demos] != [d.score for d in moved.demos]


def test_entry_point_names_the_plugin(lab, tmp_path: Path, monkeypatch) -> None:
    """An installed distribution registers its factory in the athena_ros.adapters group."""
    dist = tmp_path / "site" / "my_lab_policy-1.0.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: my-lab-policy\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text(f"[{GROUP}]\ndiffusion_unet = {PLUGIN}\n")
    monkeypatch.syspath_prepend(str(tmp_path / "site"))
    assert registered()["diffusion_unet"] == PLUGIN
    by_name, by_path = tmp_path / "name.json", tmp_path / "path.json"
    assert _curate(lab, "diffusion_unet", by_name) == 0
    assert _curate(lab, PLUGIN, by_path) == 0
    assert json.loads(by_name.read_text())["demos"] == json.loads(by_path.read_text())["demos"]


class NotAnAdapter:
    model = None


def no_model(checkpoint, config):
    return NotAnAdapter()


def broken_factory(checkpoint, config):
    raise RuntimeError("weights do not fit this architecture")


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("no_such_plugin", f"no entry point of that name in group {GROUP}"),
        ("no_such_module.x:make", "cannot import no_such_module.x"),
        ("tests.plugins.diffusion_unet:nothing", "has no attribute nothing"),
        ("tests.plugins.diffusion_unet:WEIGHTS", "WEIGHTS is not callable"),
        ("tests.test_adapter_plugins:no_model",
         "lacks episode_samples, collate, training_loss, test_quantity, model"),
        ("tests.test_adapter_plugins:broken_factory",
         "could not load checkpoint .*RuntimeError: weights do not fit"),
    ],
)
def test_bad_plugins_are_refused_naming_the_fix(lab, spec: str, message: str, tmp_path: Path,
                                                capsys) -> None:
    with pytest.raises(PluginError, match=message):
        load_adapter(spec, lab["ckpt"], None)
    assert _curate(lab, spec, tmp_path / "x.json") == 1
    assert "athena-ros curate: adapter" in capsys.readouterr().out


def test_plugin_checkpoint_that_is_not_there(lab, tmp_path: Path, capsys) -> None:
    assert cli(["curate", "--bags", str(lab["bags"]), "--mapping", "interbotix_aloha",
                "--checkpoint", str(tmp_path / "missing"), "--adapter", PLUGIN,
                "--config", str(lab["config"])]) == 1
    said = capsys.readouterr().out  # the plug-in is loaded first: it names the checkpoint
    assert "could not load checkpoint" in said and "missing" in said


@pytest.fixture(scope="module")
def own_layout(tmp_path_factory) -> dict[str, Path]:
    """Demos and labeled rollouts in our own bag layout (the curator node's default)."""
    from athena_ros.episodes import write_episode

    root = tmp_path_factory.mktemp("byo_node")
    rng = np.random.default_rng(3)
    for k in range(6):
        kind = "demo" if k < 4 else "rollout"
        qpos = np.cumsum(rng.normal(scale=0.02, size=(31 + 4 * k, 14)), axis=0)
        write_episode(root / "bags", "lab", f"{kind}-{k}", kind=kind, task="transfer_cube",
                      qpos=qpos, qvel=np.gradient(qpos, axis=0), actions=qpos[1:],
                      success=None if kind == "demo" else bool(k % 2))
    demos, _ = load_episodes(root / "bags" / "lab", kind="demo")
    ckpt = diffusion_unet.train(demos, root / "unet_ckpt", steps=30)
    config = root / "influence.yaml"
    config.write_text(yaml.safe_dump({
        "projection": {"k_in": 6, "k_out": 6}, "featurize": {"num_draws": 2},
        "store": {"root": str(root / "features")}, "hessian": {"rank": 8, "oversampling": 4},
    }))
    return {"bags": root / "bags" / "lab", "ckpt": ckpt, "config": config}


@pytest.mark.ros
@pytest.mark.slow
def test_curator_node_adapter_parameter_matches_the_cli(own_layout, tmp_path: Path,
                                                        monkeypatch) -> None:
    require("rclpy")

    from tests.nodes_harness import NodeProcess, first_curation_result

    bags, ckpt, config = own_layout["bags"], own_layout["ckpt"], own_layout["config"]
    out = tmp_path / "offline.json"
    assert cli(["curate", "--bags", str(bags), "--checkpoint", str(ckpt), "--adapter", PLUGIN,
                "--method", "athena", "--ratio", "0.25", "--config", str(config), "--out",
                str(out)]) == 0
    offline = json.loads(out.read_text())
    monkeypatch.setenv("PYTHONPATH", str(REPO))  # where the user's plug-in module lives
    params = {"bag_root": str(bags.parent), "dataset": bags.name, "checkpoint": str(ckpt),
              "method": "athena", "ratio": 0.25, "influence_config": str(config)}
    bad = NodeProcess("curator", tmp_path, {**params, "adapter": "no_such_plugin"})
    assert bad.proc.wait(timeout=60) != 0
    assert "parameter adapter: adapter 'no_such_plugin'" in bad.output()
    bad.stop()
    curator = NodeProcess("curator", tmp_path, {**params, "adapter": PLUGIN})
    live = first_curation_result(curator)
    assert live.checkpoint_id == offline["checkpoint_id"] and live.rollouts_used == 2
    by_id = {d["episode_id"]: d["score"] for d in offline["demos"]}
    assert sorted(by_id) == sorted(d.episode_id for d in live.demos)
    for d in live.demos:
        assert d.score == pytest.approx(by_id[d.episode_id], rel=1e-6)


def _autograd_projected(adapter, featurizer, sample, objective, num_draws, seed):
    """Plain autograd on one sample alone, then ``(P_in ⊗ P_out)^T vec([dW | db])`` (Eq. 5's
    exact counterpart), for every layer the featurizer projects."""
    from athena_ros.influence.adapter import draw_noise

    tau, eps = draw_noise([sample.sample_id], num_draws, adapter.noise_shape, seed,
                          dtype=torch.float64)
    adapter.model.zero_grad()
    getattr(adapter, objective)(adapter.collate([sample]), tau, eps).sum().backward()
    parts = []
    for layer in featurizer.layers:
        m = layer.module
        g = m.weight.grad.reshape(m.weight.shape[0], -1)
        if m.bias is not None:
            g = torch.cat([g, m.bias.grad[:, None]], dim=1)
        parts.append(g.T.reshape(-1) @ torch.kron(layer.p_in, layer.p_out))
    return torch.cat(parts)


def test_plugin_conv_layers_are_covered_and_exact(lab, caplog) -> None:
    """Every Conv1d and Linear of the U-Net is projected (100% of its parameters, logged), and
    its Kronecker features equal per-sample autograd gradients times the explicit projection."""
    import logging

    from athena_ros.influence.config import ProjectionConfig
    from athena_ros.influence.featurize import KroneckerFeaturizer, coverage

    adapter = load_adapter(PLUGIN, lab["ckpt"], None)
    adapter.model.double()
    convs = [n for n, m in adapter.model.named_modules() if isinstance(m, torch.nn.Conv1d)]
    linears = [n for n, m in adapter.model.named_modules() if isinstance(m, torch.nn.Linear)]
    assert len(convs) == 11 and len(linears) == 5
    with caplog.at_level(logging.INFO, logger="athena_ros.influence.featurize"):
        featurizer = KroneckerFeaturizer(adapter.model, ProjectionConfig(k_in=3, k_out=2))
    assert sorted(layer.name for layer in featurizer.layers) == sorted(convs + linears)
    covered, total = coverage(adapter.model, featurizer.layers)
    assert covered == total
    assert "projecting 16 layers" in caplog.text and "(100.00%)" in caplog.text
    assert "not projected" not in caplog.text
    episode = load_episodes(lab["bags"], kind="demo",
                            mapping=load_mapping("interbotix_aloha"))[0][0]
    samples = adapter.episode_samples(episode)[::9][:4]
    for objective in ("training_loss", "test_quantity"):
        phi = featurizer.features(adapter, samples, objective, num_draws=2, seed=5)
        for k, sample in enumerate(samples):
            ref = _autograd_projected(adapter, featurizer, sample, objective, 2, 5)
            torch.testing.assert_close(phi[k].double(), ref, rtol=1e-9, atol=1e-10)


ACT = "tests.plugins.act_policy:make_adapter"


@pytest.fixture(scope="module")
def act_lab(tmp_path_factory) -> dict[str, Path]:
    """Simulator demos; an ACT-style policy trained on them by the user's own script; its own
    rollouts, run and labeled by `eval --adapter --save-rollouts`."""
    from tests.plugins import act_policy

    root = tmp_path_factory.mktemp("act")
    bags, ckpt = root / "bags" / "act_lab", root / "act_ckpt"
    assert cli(["record-sim", "--tasks", "lift_right", "--episodes", "3", "--out",
                str(bags)]) == 0
    assert act_policy.main([str(bags), str(ckpt), "--steps", "40"]) == 0
    assert cli(["eval", "--checkpoint", str(ckpt), "--adapter", ACT, "--tasks", "lift_right",
                "--episodes", "2", "--workers", "1", "--save-rollouts", str(bags),
                "--no-progress"]) == 0
    return {"bags": bags, "ckpt": ckpt, "root": root}


def test_act_rollouts_are_the_plugins_own(act_lab) -> None:
    rollouts, _ = load_episodes(act_lab["bags"], kind="rollout")
    assert len(rollouts) == 2 and all(r.success is not None for r in rollouts)
    assert {r.ground_truth["adapter"] for r in rollouts} == {ACT}
    # The executed actions are the plug-in's chunks: act on the first state gives them.
    adapter = load_adapter(ACT, act_lab["ckpt"], None)
    first = rollouts[0]
    chunk = adapter.act({"qpos": first.qpos[0], "qvel": first.qvel[0], "task": first.task})
    np.testing.assert_allclose(first.actions[:10], chunk[:10], rtol=1e-5, atol=1e-5)


def test_act_policy_is_curated_with_the_default_config(act_lab, tmp_path: Path) -> None:
    """No --config: the shipped config/influence.yaml alone. >= 90% of ACT's parameters are
    projected (attention's packed projections included), and the result and the report say
    so."""
    from athena_ros.influence.config import InfluenceConfig

    out = tmp_path / "act.json"
    assert cli(["curate", "--bags", str(act_lab["bags"]), "--checkpoint", str(act_lab["ckpt"]),
                "--adapter", ACT, "--method", "athena", "--ratio", "0.34", "--out",
                str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["rollouts_used"] == 2 and not result["skipped"]
    assert result["tasks"] == {"lift_right": {"total": 3, "kept": 2}}
    cov = result["coverage"]
    assert cov["share"] >= 0.9 and cov["projected"] > 0.9 * 170_000
    att = cov["by_type"]["MultiheadAttention"]
    assert att["projected"] == att["total"] > 0.3 * cov["total"]
    assert set(cov["excluded"]) == {"obs_pos", "queries"}  # one call for the whole batch
    assert all(name for name in cov["not_projected"])
    shipped = InfluenceConfig.shipped()
    assert result["config"]["featurize"] == dataclasses.asdict(shipped.featurize)
    assert result["config"]["projection"] == dataclasses.asdict(shipped.projection)
    page = (tmp_path / "index.html").read_text()
    assert "Policy coverage: " in page and "MultiheadAttention" in page


def test_broken_plugin_is_refused_before_the_data_is_read(act_lab, tmp_path: Path,
                                                          capsys) -> None:
    """A dataset that cannot be read (no episodes at all) with a plug-in that cannot load:
    the refusal names the plug-in, so it came first."""
    empty = tmp_path / "bags" / "empty"
    empty.mkdir(parents=True)
    args = ["curate", "--bags", str(empty), "--checkpoint", str(act_lab["ckpt"]),
            "--method", "athena", "--ratio", "0.34", "--adapter"]
    assert cli([*args, ACT]) == 1
    assert "no readable demo episodes" in capsys.readouterr().out  # what reading says
    assert cli([*args, "tests.test_adapter_plugins:broken_factory"]) == 1
    said = capsys.readouterr().out
    assert "could not load checkpoint" in said and "weights do not fit" in said
    assert "no readable demo" not in said


def _result_and_warning(curator, wait_for) -> tuple[object, str]:
    """The curator's first CurationResult and its /diagnostics WARN message; stops it."""
    import rclpy
    from athena_msgs.msg import CurationResult
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from rclpy.executors import SingleThreadedExecutor

    from athena_ros.nodes.common import LATCHED
    from tests.rosgraph import ros_context

    results, warnings = [], []

    def on_diagnostics(array) -> None:
        warnings.extend(s.message for s in array.status
                        if s.name.endswith("curator") and s.level == DiagnosticStatus.WARN)

    try:
        with ros_context() as context:
            node = rclpy.create_node("listener", context=context)
            node.create_subscription(CurationResult, "/athena/retained_demos", results.append,
                                     LATCHED)
            node.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, 50)
            executor = SingleThreadedExecutor(context=context)
            executor.add_node(node)
            wait_for(executor, lambda: bool(results) and bool(warnings),
                     "CurationResult and the coverage warning", 300, [curator])
            executor.shutdown()
    finally:
        curator.stop()
    return results[0], warnings[0]


@pytest.mark.ros
@pytest.mark.slow
def test_act_policy_through_the_curator_node_and_policy_runner(act_lab, tmp_path: Path,
                                                               monkeypatch) -> None:
    """The curator node, given only the adapter (no influence config: the shipped one),
    publishes the CLI's scores; policy_runner's ``adapter`` drives the robot with the plug-in's
    ``act``, and the recorder records that rollout."""
    require("rclpy")
    from tests.nodes_harness import NodeProcess, wait_for

    bags, ckpt = act_lab["bags"], act_lab["ckpt"]
    out = tmp_path / "offline.json"
    assert cli(["curate", "--bags", str(bags), "--checkpoint", str(ckpt), "--adapter", ACT,
                "--method", "athena", "--ratio", "0.34", "--out", str(out)]) == 0
    offline = json.loads(out.read_text())
    monkeypatch.setenv("PYTHONPATH", str(REPO))  # where the user's plug-in module lives
    strict = tmp_path / "strict.yaml"  # a guard above ACT's 98.7%: not a feature key
    strict.write_text(yaml.safe_dump({"projection": {"min_coverage": 0.995}}))
    curator = NodeProcess("curator", tmp_path, {
        "bag_root": str(bags.parent), "dataset": bags.name, "checkpoint": str(ckpt),
        "method": "athena", "ratio": 0.34, "adapter": ACT, "influence_config": str(strict)})
    live, warned = _result_and_warning(curator, wait_for)
    assert "below projection.min_coverage 100%" in warned  # 99.5% printed as 100%
    assert live.rollouts_used == 2
    by_id = {d["episode_id"]: d["score"] for d in offline["demos"]}
    for d in live.demos:
        assert d.score == pytest.approx(by_id[d.episode_id], rel=1e-5)
    import rclpy
    from athena_msgs.msg import EpisodeEvent

    from athena_ros.episodes.reader import read_episode
    from athena_ros.nodes.common import events_qos
    from tests.rosgraph import ros_context

    procs = [NodeProcess("sim_robot", tmp_path),
             NodeProcess("recorder", tmp_path, {"bag_root": str(tmp_path / "live"),
                                                "dataset": "act", "min_free_mb": 1.0}),
             NodeProcess("policy_runner", tmp_path, {
                 "checkpoint": str(ckpt), "adapter": ACT, "tasks": ["lift_right"],
                 "rollouts_per_task": 1, "max_steps": 25, "run_on_start": True})]
    events: list = []
    try:
        with ros_context() as context:
            from rclpy.executors import SingleThreadedExecutor

            node = rclpy.create_node("act_client", context=context)
            node.create_subscription(EpisodeEvent, "/athena/episodes", events.append,
                                     events_qos())
            executor = SingleThreadedExecutor(context=context)
            executor.add_node(node)
            wait_for(executor, lambda: any(e.event == EpisodeEvent.EVENT_SAVED for e in events),
                     "the plug-in's saved rollout", 180, procs)
            executor.shutdown()
    finally:
        for p in procs:
            p.stop()
    ep = read_episode(next(e for e in events if e.event == EpisodeEvent.EVENT_SAVED).path)
    assert ep.kind == "rollout" and ep.length >= 20
    # The runner acted with the plug-in (the recorded samples are aligned by receipt time, so
    # the state each chunk was computed from is not exactly a recorded one).
    said = procs[2].log_path.read_text()
    assert f"(plug-in {ACT}, ACTAdapter.act); observing qpos+qvel (28-D)" in said


@pytest.mark.ros
@pytest.mark.slow
def test_loop_runs_curates_and_retrains_the_plugin_policy(tmp_path: Path, monkeypatch) -> None:
    """`loop --adapter --trainer`: the plug-in's own training makes the initial policy, its
    act makes the rollouts, the curator scores with it, and the finetuner hands the retained
    demos to its trainer."""
    require("rclpy")
    from athena_ros.nodes.loop import CurationLoop, LoopConfig

    monkeypatch.setenv("PYTHONPATH", str(REPO))
    cfg = LoopConfig(bag_root=tmp_path / "bags", dataset="act_loop", tasks=("lift_right",),
                     demos_per_task=3, rollouts_per_task=2, method="athena", ratio=0.34,
                     real_time_factor=50.0, log_dir=tmp_path / "logs", adapter=ACT,
                     trainer="tests.plugins.act_policy:fit")
    with CurationLoop(cfg, say=lambda _: None) as loop:
        demo_ids = loop.record_demos()
        assert (loop.train_initial() / "act.json").is_file()
        loop.start_curation_nodes()
        outcomes = loop.run_rollouts()
        assert sum(len(v) for v in outcomes.values()) == 2
        result, update = loop.curate_and_finetune()
    assert {d.episode_id for d in result.demos} == set(demo_ids)
    assert result.rollouts_used == 2 and result.adapter == ACT
    kept = {d.episode_id for d in result.demos if d.kept}
    assert set(update.retained_ids) == kept and len(kept) == 2
    assert (Path(update.checkpoint_path) / "act.json").is_file()  # the plug-in's trainer wrote it
    runner_log = (cfg.log_dir / "policy_runner.log").read_text()
    assert f"(plug-in {ACT}, ACTAdapter.act)" in runner_log


def test_low_coverage_is_a_warning_in_the_result_and_the_report(act_lab, tmp_path: Path) -> None:
    """Attention left out by the user's config: the run goes on, and the result, its warnings
    and the report say how little is projected and what is not."""
    config = tmp_path / "no_attention.yaml"
    config.write_text(yaml.safe_dump({"projection": {"exclude": ["*_proj"]}}))
    out = tmp_path / "low.json"
    assert cli(["curate", "--bags", str(act_lab["bags"]), "--checkpoint", str(act_lab["ckpt"]),
                "--adapter", ACT, "--method", "athena", "--ratio", "0.34", "--config",
                str(config), "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    cov = result["coverage"]
    assert cov["share"] < 0.9 and cov["by_type"]["MultiheadAttention"]["projected"] == 0
    assert "encoder.layers.0.self_attn.in_proj_weight" in cov["not_projected"]
    assert cov["warning"] in result["warnings"]
    assert "below projection.min_coverage 90%" in cov["warning"]
    page = (tmp_path / "index.html").read_text()
    assert "below projection.min_coverage 90%" in page


def test_self_influence_reports_the_coverage_too(act_lab, tmp_path: Path) -> None:
    out = tmp_path / "si.json"
    assert cli(["curate", "--bags", str(act_lab["bags"]), "--checkpoint", str(act_lab["ckpt"]),
                "--adapter", ACT, "--method", "self_influence", "--ratio", "0.34", "--out",
                str(out)]) == 0
    cov = json.loads(out.read_text())["coverage"]
    assert cov["share"] >= 0.9 and set(cov["excluded"]) == {"obs_pos", "queries"}
