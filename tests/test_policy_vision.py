"""The vision policy: a conv encoder selected by the observation spec, trained from images,
featurized by the influence engine (conv Kronecker features = dense reference), checkpointed
with its spec."""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np
import pytest
import torch
from policy_helpers import TASK_NAMES, synthetic_episode, tiny_config

from athena_ros.episodes.observation import ObservationSpec
from athena_ros.influence.config import ProjectionConfig
from athena_ros.influence.dense import dense_features
from athena_ros.influence.featurize import KroneckerFeaturizer
from athena_ros.policy.adapter import FlowMatchingAdapter
from athena_ros.policy.checkpoint import load_policy, read_spec
from athena_ros.policy.config import PolicyConfig, TrainConfig
from athena_ros.policy.data import TrainingSet
from athena_ros.policy.encoder import ConvEncoder, register_encoder
from athena_ros.policy.model import FlowMatchingPolicy
from athena_ros.policy.rollout import ChunkExecutor
from athena_ros.policy.train import train_policy

SPEC = ObservationSpec(object_pose=False, cameras=("cam_high", "cam_left_wrist"),
                       image_size=(8, 10))


def vision_episode(task: str, seed: int, length: int = 12):
    ep = synthetic_episode(task, seed, length)
    rng = np.random.default_rng(seed)
    images = {c: rng.integers(0, 255, (length, 8, 10, 3), dtype=np.uint8) for c in SPEC.cameras}
    return dataclasses.replace(ep, images=images, object_pose=None)


def vision_config(**kw) -> PolicyConfig:
    return tiny_config(observation=SPEC, image_features=6, **kw)


def test_the_spec_selects_the_encoder_and_sets_the_state_dim():
    model = FlowMatchingPolicy(vision_config())
    assert isinstance(model.encoder, ConvEncoder) and model.config.obs_dim == 28
    assert FlowMatchingPolicy(tiny_config()).encoder is None
    with pytest.raises(ValueError, match="does not match the observation spec"):
        PolicyConfig(tasks=TASK_NAMES, obs_dim=35, observation=SPEC)
    with pytest.raises(ValueError, match="not registered"):
        FlowMatchingPolicy(vision_config(image_encoder="nope"))


def test_a_users_encoder_plugs_in_by_name():
    class Flat(torch.nn.Module):
        def __init__(self, c: PolicyConfig) -> None:
            super().__init__()
            h, w = c.observation.image_size
            self.out_features = 5
            self.fc = torch.nn.Linear(len(c.observation.cameras) * 3 * h * w, 5)

        def forward(self, images):
            return self.fc(images.flatten(1))

    register_encoder("flat_test", Flat)
    model = FlowMatchingPolicy(vision_config(image_encoder="flat_test"))
    batch = FlowMatchingAdapter(model).collate(
        FlowMatchingAdapter(model).episode_samples(vision_episode("lift_left", 0))[:3])
    assert model.features(batch["obs"], batch["images"]).shape == (3, 28 + 5)


def test_vision_samples_carry_images_and_the_features_see_them():
    model = FlowMatchingPolicy(vision_config()).double()
    adapter = FlowMatchingAdapter(model)
    samples = adapter.episode_samples(vision_episode("lift_left", 1))
    assert samples[0].images.shape == (2, 3, 8, 10) and samples[0].obs.shape == (28,)
    batch = adapter.collate(samples[:2])
    other = dict(batch, images=255 - batch["images"])
    tau = torch.full((2, 1), 0.5, dtype=torch.float64)
    eps = torch.zeros(2, 1, 4, 14, dtype=torch.float64)
    feats, others = (model.features(b["obs"], b["images"]) for b in (batch, other))
    assert torch.equal(feats[:, :28], others[:, :28])
    assert (feats[:, 28:] - others[:, 28:]).abs().max() > 1e-3
    assert not torch.equal(adapter.training_loss(batch, tau, eps),
                           adapter.training_loss(other, tau, eps))


@pytest.mark.parametrize("objective", ["training_loss", "test_quantity"])
def test_vision_policy_kronecker_features_equal_the_dense_reference(objective, caplog):
    torch.manual_seed(0)
    model = FlowMatchingPolicy(vision_config()).double()
    adapter = FlowMatchingAdapter(model)
    samples = adapter.episode_samples(vision_episode("lift_right", 2, 5))
    with caplog.at_level(logging.INFO, logger="athena_ros.influence.featurize"):
        feat = KroneckerFeaturizer(model, ProjectionConfig(k_in=3, k_out=3, seed=2))
    names = [layer.name for layer in feat.layers]
    assert {"encoder.conv1", "encoder.conv2", "encoder.conv3", "encoder.proj"} <= set(names)
    total = sum(p.numel() for p in model.parameters())
    assert f"{total} of {total} parameters (100.00%)" in caplog.text
    kron = feat.features(adapter, samples, objective, 2, 7)
    dense = dense_features(adapter, feat.layers, samples, objective, 2, 7)
    torch.testing.assert_close(kron, dense, rtol=1e-8, atol=1e-10)


def test_vision_training_checkpoint_and_acting(tmp_path: Path):
    episodes = [vision_episode(t, s) for t in TASK_NAMES for s in range(2)]
    data = TrainingSet.from_episodes(episodes, 4, SPEC)
    assert data.images.shape == (48, 2, 3, 8, 10) and data.images.dtype == torch.uint8
    cfg = vision_config()
    out = tmp_path / "ckpt"
    model = train_policy(episodes, out, cfg, TrainConfig(steps=6, batch_size=8, warmup_steps=2,
                                                         checkpoint_every=3), progress=False)
    assert read_spec(out) == SPEC
    loaded = load_policy(out)
    sd = model.state_dict()
    assert all(torch.equal(v, sd[k]) for k, v in loaded.state_dict().items())
    ep = episodes[0]
    executor = ChunkExecutor(loaded, ep.task, seed=3)
    with torch.inference_mode():
        action = executor.act(ep.state(SPEC)[0], ep.image_stack(SPEC)[0])
    assert action.shape == (14,) and np.isfinite(action).all()
    with pytest.raises(ValueError, match="no images were given"), torch.inference_mode():
        ChunkExecutor(loaded, ep.task, seed=3).act(ep.state(SPEC)[0])


def test_vision_rollouts_in_the_simulator_render_the_cameras():
    from athena_ros.policy.rollout import run_rollout, run_rollouts_batched
    from athena_ros.sim import AlohaSim

    spec = ObservationSpec(object_pose=False, cameras=("cam_high", "cam_left_wrist"),
                           image_size=(12, 16))
    torch.manual_seed(0)
    policy = FlowMatchingPolicy(tiny_config(observation=spec, image_features=4)).eval()
    sims = [AlohaSim(image_size=(24, 32)) for _ in range(2)]
    try:
        rollout = run_rollout(policy, sims[0], "lift_right", 3, steps=4)
        assert rollout.actions.shape == (4, 14) and np.isfinite(rollout.actions).all()
        assert len(run_rollouts_batched(policy, sims, "lift_right", [3, 4], steps=4)) == 2
    finally:
        for sim in sims:
            sim.close()


def test_a_rollout_renders_the_cameras_only_when_it_samples_a_chunk():
    from athena_ros.policy.rollout import run_rollout
    from athena_ros.sim import AlohaSim

    spec = ObservationSpec(object_pose=False, cameras=("cam_high",), image_size=(6, 8))
    policy = FlowMatchingPolicy(tiny_config(observation=spec, image_features=4)).eval()
    sim = AlohaSim(image_size=(24, 32))
    rendered = []
    render = sim.render
    sim.render = lambda camera: rendered.append(sim.steps) or render(camera)
    try:
        run_rollout(policy, sim, "lift_right", 3, steps=7)  # execute 2: chunks at 0, 2, 4, 6
    finally:
        sim.close()
    assert rendered == [0, 2, 4, 6]


def test_bench_vision_quick_covers_the_policy_and_matches_dense(tmp_path: Path):
    import json

    from athena_ros.cli import main as cli

    out = tmp_path / "vision.json"
    assert cli(["bench", "vision", "--quick", "--results", "", "--out", str(out)]) == 0
    r = json.loads(out.read_text())["result"]
    assert r["covered"] == r["parameters"] and r["conv_layers"] == 3
    assert r["max_rel_error_vs_dense"] < 1e-4 and r["train_step_ms"] > 0
