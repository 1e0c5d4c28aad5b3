"""The whole loop with every node as its own process on a localhost-only graph, and
the curator found and started the way `ros2 run athena_ros curator` does."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from tests.ros_required import require

require("rclpy")

import rclpy  # noqa: E402
from athena_msgs.msg import RolloutLabel  # noqa: E402
from athena_msgs.srv import Curate  # noqa: E402
from rcl_interfaces.srv import ListParameters  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402

from athena_ros.curation.methods import DEFAULT_METHOD  # noqa: E402
from athena_ros.episodes import facts as F  # noqa: E402
from athena_ros.episodes.reader import list_episodes, read_episode  # noqa: E402
from athena_ros.nodes.loop import CurationLoop, LoopConfig  # noqa: E402
from athena_ros.policy.checkpoint import read_config  # noqa: E402
from tests.nodes_harness import NodeProcess, call, executable, wait_for  # noqa: E402
from tests.rosgraph import ros_context  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.slow]


def test_curator_comes_up_like_ros2_run_and_rejects_bad_requests(tmp_path: Path) -> None:
    exe = executable("curator")
    assert exe.parent.parts[-2:] == ("lib", "athena_ros") and exe.is_file()
    params = Path(__file__).resolve().parents[1] / "config" / "curator.yaml"
    curator = NodeProcess("curator", tmp_path, {"bag_root": str(tmp_path / "bags")},
                          params_file=params)
    try:
        with ros_context() as context:
            node = rclpy.create_node("probe", context=context)
            executor = SingleThreadedExecutor(context=context)
            executor.add_node(node)
            wait_for(executor, lambda: "curator" in node.get_node_names(), "curator on the graph",
                     60, [curator])
            for request, expected in (
                (Curate.Request(dataset="sim_demo", method="athena", ratio=1.0), "ratio"),
                (Curate.Request(dataset="sim_demo", method="vibes", ratio=0.5), "unknown method"),
                (Curate.Request(dataset="../etc", method="athena", ratio=0.5), "invalid dataset"),
                (Curate.Request(dataset="absent", method="athena", ratio=0.5), "no dataset"),
            ):
                response = call(node, executor, Curate, "/curator/curate", request)
                assert not response.success and expected in response.message, response.message
            # its parameters are config/curator.yaml's keys, no more, no fewer
            listed: set[str] = set()

            def parameters() -> bool:
                listed.clear()
                listed.update(call(node, executor, ListParameters, "/curator/list_parameters",
                                   ListParameters.Request()).result.names)
                return expected <= listed

            expected = set(yaml.safe_load(params.read_text())["curator"]["ros__parameters"])
            wait_for(executor, parameters, "the curator's parameters", 60, [curator])
            assert listed - expected <= {"use_sim_time", "start_type_description_service"}
            assert curator.alive()
            executor.shutdown()
    finally:
        curator.stop()


def test_whole_loop_on_a_real_graph(tmp_path: Path) -> None:
    cfg = LoopConfig(
        bag_root=tmp_path / "bags", dataset="loop_test", tasks=("lift_right", "lift_left"),
        demos_per_task=3, rollouts_per_task=2, ratio=0.5, preset="tiny", train_steps=60,
        finetune_steps=40, finetune_init="warm_start", real_time_factor=50.0,
        log_dir=tmp_path / "logs",
    )
    dataset = cfg.bag_root / cfg.dataset
    with CurationLoop(cfg, say=lambda _: None) as loop:
        demo_ids = loop.record_demos()
        loop.train_initial()
        loop.start_curation_nodes()
        loop.run_rollouts()
        rollouts = loop.labeled()
        assert len(rollouts) == 4
        # The operator overrides the automatic label of the first rollout.
        first = read_episode(rollouts[0].path)
        labels = loop.node.create_publisher(RolloutLabel, "/athena/rollout_labels", 10)
        loop.wait(lambda: labels.get_subscription_count() > 0, "labeler")
        labels.publish(RolloutLabel(episode_id=first.episode_id, success=not first.success,
                                    source=RolloutLabel.SOURCE_OPERATOR, note="operator"))
        loop.wait(lambda: len(loop.labeled()) == 5, "operator label applied")
        result, update = loop.curate_and_finetune()

    catalog = {i.episode_id: i for i in list_episodes(dataset)}
    demos = {e for e, i in catalog.items() if i.kind == F.KIND_DEMO}
    assert demos == set(demo_ids) and len(demos) == 6
    relabeled = read_episode(first.path)
    assert relabeled.success is (not first.success)
    assert relabeled.custom_data[F.KEY_LABEL_SOURCE] == "operator"

    assert result.dataset == cfg.dataset and result.method == DEFAULT_METHOD
    assert {d.episode_id for d in result.demos} == demos
    kept = {d.episode_id for d in result.demos if d.kept}
    assert len(kept) == 3  # ratio 0.5 of 6 demos removed
    assert result.rollouts_used == 4
    assert {t.task: t.total for t in result.tasks} == {"lift_left": 3, "lift_right": 3}
    assert sum(t.kept for t in result.tasks) == 3

    assert not update.trained_on_all and set(update.retained_ids) == kept
    trained = read_config(update.checkpoint_path)
    assert set(trained["episodes"]) == kept  # the checkpoint saw exactly the kept demos
    assert update.steps == 60 + 40  # warm start: the initial 60 steps, then 40 on the kept
    assert (cfg.bag_root / f"{cfg.dataset}_report" / f"curation_{DEFAULT_METHOD}.json").is_file()


def test_every_node_starts_from_its_parameter_file(tmp_path: Path) -> None:
    config = Path(__file__).resolve().parents[1] / "config"
    names = ["sim_robot", "recorder", "labeler", "curator", "finetuner", "policy_runner"]
    bag_root = {"bag_root": str(tmp_path / "bags")}
    procs = [
        NodeProcess(name, tmp_path, {} if name in ("sim_robot", "policy_runner") else bag_root,
                    params_file=config / f"{name}.yaml")
        for name in names
    ]
    try:
        with ros_context() as context:
            node = rclpy.create_node("probe", context=context)
            executor = SingleThreadedExecutor(context=context)
            executor.add_node(node)
            wait_for(executor, lambda: set(names) <= set(node.get_node_names()),
                     "all six nodes on the graph", 90, procs)
            wanted = {"/recorder/start_episode", "/recorder/stop_episode",
                      "/recorder/discard_episode", "/curator/curate", "/sim_robot/reset",
                      "/policy_runner/run_rollouts"}
            # A node is on the graph before its constructor has created its services.
            wait_for(executor, lambda: wanted <= {name for name, _ in
                                                  node.get_service_names_and_types()},
                     f"services {sorted(wanted)}", 90, procs)
            executor.shutdown()
    finally:
        for p in procs:
            p.stop()
