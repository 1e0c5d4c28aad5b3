"""One training request: ``athena-ros train``, the finetuner's parameters and ``loop`` build the
same :class:`TrainRequest` from the same inputs, validated in one place."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from athena_ros.cli import build_parser
from athena_ros.policy.request import TrainRequest, node_fields, node_parameters

YAML = Path(__file__).resolve().parents[1] / "config" / "finetuner.yaml"
SAME = {"init": "base", "preset": "tiny", "steps": 40, "batch_size": 8, "seed": 3,
        "obs": "images", "image_size": "12x16"}


def _from_train_flags(**values) -> TrainRequest:
    argv = ["train", "--bags", "b", "--out", "o"]
    for key, value in values.items():
        argv += ["--" + key.replace("_", "-"), str(value)]
    return TrainRequest.from_namespace(build_parser().parse_args(argv))


def _from_node_parameters(**values) -> TrainRequest:
    """What the finetuner does with its parameters: config/finetuner.yaml's, overridden."""
    params = yaml.safe_load(YAML.read_text())["finetuner"]["ros__parameters"]
    return TrainRequest.from_parameters({**params, **values})


def _from_loop(**values) -> tuple[TrainRequest, TrainRequest]:
    """The loop's initial request, and the request its finetuner builds from the parameters
    the loop starts it with."""
    from tests.ros_required import require

    require("rclpy")
    from athena_ros.nodes.loop import CurationLoop, LoopConfig

    h, w = (int(v) for v in values.pop("image_size").split("x"))
    steps = values.pop("steps")
    cfg = LoopConfig(**values, train_steps=steps, finetune_steps=steps, image_size=(h, w))
    loop = CurationLoop(cfg)
    return cfg.train_request(), TrainRequest.from_parameters(loop.finetuner_parameters())


def test_the_three_doors_build_equal_requests_from_equal_inputs() -> None:
    from_train = _from_train_flags(**SAME)
    from_node = _from_node_parameters(**SAME)
    initial, curated = _from_loop(**SAME)
    assert from_train == from_node == initial == curated
    assert from_train == TrainRequest(**SAME)
    # and from other inputs, other (equal) requests: the doors do not just return defaults
    other = {**SAME, "init": "scratch", "steps": 7, "seed": 11, "obs": "state"}
    assert _from_train_flags(**other) == _from_node_parameters(**other) == _from_loop(**other)[0]
    assert _from_train_flags(**other) != from_train


def test_the_node_defaults_are_the_request_defaults_and_the_yaml_says_them() -> None:
    params = yaml.safe_load(YAML.read_text())["finetuner"]["ros__parameters"]
    for name, (default, _help) in node_parameters().items():
        assert params[name] == default, name
    assert _from_node_parameters() == TrainRequest()
    cli_only = {f.name for f in TrainRequest.__dataclass_fields__.values()} - {
        f.name for f in node_fields()}
    assert not cli_only & set(params) - {"threads"}  # the node's threads is bound_work's


@pytest.mark.parametrize("bad, match", [
    ({"preset": "huge"}, "unknown preset"),
    ({"steps": -1}, "steps must be >= 0"),
    ({"batch_size": 0}, "batch_size must be >= 1"),
    ({"image_size": "big"}, "image_size must be HxW"),
])
def test_every_door_refuses_a_bad_request_with_one_message(bad, match) -> None:
    for door in (_from_train_flags, _from_node_parameters,
                 lambda **values: TrainRequest.from_dict(values)):
        with pytest.raises(ValueError, match=match):
            door(**bad)


def test_the_request_builds_the_configs() -> None:
    from athena_ros.episodes.mapping import ATHENA

    req = TrainRequest(preset="tiny", hidden=48, steps=9, batch_size=4, seed=5, lr=3e-4)
    spec = req.spec(ATHENA)
    policy = req.policy_config(spec, ("lift_right",))
    assert (policy.hidden, policy.blocks, policy.tasks) == (48, 1, ("lift_right",))
    assert spec.describe().startswith("qpos+qvel+object_pose")  # state: the mapping has a pose
    train = req.train_config(threads=2)
    assert (train.steps, train.batch_size, train.seed, train.lr, train.threads) == (
        9, 4, 5, 3e-4, 2)
