"""Our trainer honours a curation inside demonstrations: a segment result trains on the kept
stretches only (each chunked as an episode of its own), a weights result weights each sample's
loss by its frame's weight, and a demo result trains exactly as before."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from athena_ros.cli import main as cli
from athena_ros.curation import trim
from athena_ros.curation.job import CurationOutcome, DemoResult
from athena_ros.curation.stretches import DemoFrames, Stretch
from athena_ros.episodes.mapping import ATHENA
from athena_ros.episodes.observation import ObservationSpec
from athena_ros.episodes.reader import load_episodes
from athena_ros.episodes.source import reading_of
from athena_ros.policy.config import TrainConfig
from athena_ros.policy.data import KeptFrames, TrainingSet
from athena_ros.policy.flow import flow_matching_loss
from athena_ros.policy.model import FlowMatchingPolicy
from athena_ros.policy.train import _Run, batch_loss
from tests.policy_helpers import synthetic_episode, tiny_config, write_synthetic_dataset

H = 4  # tiny_config's horizon
PROPRIO = ObservationSpec(object_pose=False)


def _model(data: TrainingSet) -> FlowMatchingPolicy:
    torch.manual_seed(0)
    model = FlowMatchingPolicy(tiny_config(observation=PROPRIO))
    model.set_normalization(*data.statistics(model))
    return model


def test_the_weighted_loss_is_the_hand_computed_weighted_mean() -> None:
    e = synthetic_episode("lift_left", 0, length=12)
    weights = np.linspace(0.1, 1.0, 12)
    weights[3] = 0.0
    data = TrainingSet.from_episodes([e], H, PROPRIO, {e.episode_id: KeptFrames(
        12, ((0, 12),), weights)})
    assert len(data) == 11 and data.weights is not None  # the weight-0 frame is absent
    model = _model(data)
    start = copy.deepcopy(model)
    cfg = TrainConfig(steps=1, batch_size=6, state_noise=0.0, warmup_steps=1)
    generator = torch.Generator().manual_seed(7)
    run = _Run(Path("unused"), model, None, torch.optim.Adam(model.parameters(), lr=1e-3),
               generator)
    got = run.step(data, data.normalized(model), cfg, 0)
    # the same draws by hand, and the weighted mean in float64
    g = torch.Generator().manual_seed(7)
    idx = torch.randint(len(data), (6,), generator=g)
    tau = torch.rand(6, 1, generator=g)
    eps = torch.randn(6, 1, H, 14, generator=g)
    batch = {k: v[idx] for k, v in data.normalized(start).items()}
    with torch.no_grad():
        per = flow_matching_loss(start, batch, tau, eps).double().numpy()
    w = np.delete(weights, 3)[idx.numpy()]
    assert got == pytest.approx((w * per).sum() / w.sum() / (H * 14), rel=1e-5)
    assert got != pytest.approx(per.mean() / (H * 14), rel=1e-3)  # the weights mattered


def test_weight_zero_frames_do_not_change_the_gradient() -> None:
    e = synthetic_episode("lift_left", 1, length=10)
    weights = np.ones(10)
    weights[[2, 7]] = 0.0
    kept = {e.episode_id: KeptFrames(10, ((0, 10),), weights)}
    data = TrainingSet.from_episodes([e], H, PROPRIO, kept)
    # a weight-0 frame's own observation reaches no sample: garbage there changes nothing
    qpos = e.qpos.copy()
    qpos[[2, 7]] = 1e3
    other = TrainingSet.from_episodes([type(e)(**{**vars(e), "qpos": qpos})], H, PROPRIO, kept)
    assert torch.equal(data.obs, other.obs) and torch.equal(data.actions, other.actions)
    # in a batch, a weight-0 sample's gradient is zero: the same as leaving it out
    model = _model(data)
    full = data.normalized(model)
    tau, eps = torch.rand(len(data), 1), torch.randn(len(data), 1, H, 14)
    w = torch.linspace(0.2, 1.0, len(data))
    w[[1, 4]] = 0.0

    def grad(rows: torch.Tensor, noise: float = 0.0) -> list[torch.Tensor]:
        model.zero_grad()
        batch = {k: v[rows].clone() for k, v in full.items()}
        batch["obs"][w[rows] == 0] += noise  # a changed weight-0 sample
        batch_loss(flow_matching_loss(model, batch, tau[rows], eps[rows]), w[rows]).backward()
        return [p.grad.clone() for p in model.parameters()]

    everything = torch.arange(len(data))
    for a, b, c in zip(grad(everything), grad(everything[w > 0]), grad(everything, 5.0),
                       strict=True):
        torch.testing.assert_close(a, b)
        torch.testing.assert_close(a, c)


def test_a_kept_stretch_is_chunked_as_an_episode_of_its_own() -> None:
    e = synthetic_episode("lift_left", 2, length=20)
    data = TrainingSet.from_episodes([e], H, PROPRIO, {e.episode_id: KeptFrames(
        20, ((0, 8), (12, 20)))})
    assert len(data) == 16 and data.weights is None
    alone = TrainingSet.from_episodes([type(e)(**{**vars(e), "actions": e.actions[0:8],
                                                   "qpos": e.qpos[0:8], "qvel": e.qvel[0:8],
                                                   "timestamps_ns": e.timestamps_ns[0:8]})],
                                      H, PROPRIO)
    torch.testing.assert_close(data.actions[:8], alone.actions)
    # the last sample before the cut holds frame 7's action, never frame 12's
    last = data.actions[7].numpy()
    np.testing.assert_allclose(last, np.repeat(e.actions[7:8], H, 0).astype(np.float32))
    np.testing.assert_allclose(data.actions[8, 0].numpy(), e.actions[12].astype(np.float32))


def _result(bags: Path, frames: list[DemoFrames], kept: dict[str, bool],
            granularity: str) -> dict:
    demos = [DemoResult(eid, eid.split("-")[1], float(i), k) for i, (eid, k)
             in enumerate(kept.items())]
    outcome = CurationOutcome(
        dataset=bags.name, method="hand", ratio=0.3, checkpoint_id="", demos=demos, tasks={},
        rollouts_used=0, source=str(bags.resolve()),
        source_reading=reading_of(bags, ATHENA, ATHENA.name).to_dict(),
        granularity=granularity, frames=[f.to_dict() for f in frames])
    return outcome.to_dict()


def _stretches(ts: np.ndarray, cuts: list[tuple[int, int, bool]]) -> list[Stretch]:
    return [Stretch(a, b, k, 0.0, int(ts[a]), int(ts[b - 1])) for a, b, k in cuts]


TRAIN = ["--preset", "tiny", "--steps", "2", "--batch-size", "4", "--horizon", str(H),
         "--execute", "2", "--obs", "proprio", "--no-progress"]


def test_train_with_a_segment_result_trains_only_on_kept_frames(tmp_path: Path,
                                                               capsys) -> None:
    bags = write_synthetic_dataset(tmp_path, "ds", per_task=2, length=30)
    episodes, _ = load_episodes(bags)
    ids = [e.episode_id for e in episodes]
    ts = episodes[0].timestamps_ns
    frames = [
        # 0..10 kept (10), 10..13 removed, 13..16 kept but shorter than H=4: dropped, rest kept
        DemoFrames(ids[0], 30, _stretches(ts, [(0, 10, True), (10, 13, False),
                                               (13, 16, True), (16, 17, False),
                                               (17, 30, True)])),
        DemoFrames(ids[1], 30, _stretches(ts, [(0, 30, False)])),  # removed whole
    ]
    result = tmp_path / "segment.json"
    result.write_text(json.dumps(_result(bags, frames, {i: True for i in ids}, "segment")))
    out = tmp_path / "ckpt"
    assert cli(["train", "--bags", str(bags), "--curation", str(result), "--out", str(out),
                *TRAIN]) == 0
    assert '"trimmed_demos": 1' in capsys.readouterr().out  # the CLI says what it trained on
    config = json.loads((out / "config.json").read_text())
    assert config["episodes"] == [ids[0], ids[2], ids[3]]  # ids[1]: nothing kept
    assert config["num_samples"] == 10 + 13 + 30 + 30
    assert config["curation"]["trimmed_demos"] == 1 and not config["weighted"]
    assert len(config["curation"]["dropped_stretches"]) == 1
    assert "fewer than the policy's chunk of 4" in config["curation"]["dropped_stretches"][0]


def test_a_weights_result_weights_the_samples_and_a_demo_result_trains_as_before(
        tmp_path: Path) -> None:
    bags = write_synthetic_dataset(tmp_path, "ds", per_task=1, length=30)
    episodes, _ = load_episodes(bags)
    ids = [e.episode_id for e in episodes]
    w = np.linspace(0.0, 1.0, 30)
    frames = [DemoFrames(ids[0], 30, _stretches(episodes[0].timestamps_ns, [(0, 30, True)]),
                         list(w))]
    result = tmp_path / "weights.json"
    result.write_text(json.dumps(_result(bags, frames, {i: True for i in ids}, "weights")))
    sel = trim.selection(json.loads(result.read_text()), H)
    kept = trim.kept_frames(sel, episodes)
    data = TrainingSet.from_episodes(episodes, H, PROPRIO, kept)
    assert len(data) == 29 + 30  # frame 0 has weight 0
    np.testing.assert_allclose(data.weights.numpy(), np.r_[w[1:], np.ones(30)], rtol=1e-6)
    out = tmp_path / "w"
    assert cli(["train", "--bags", str(bags), "--curation", str(result), "--out", str(out),
                *TRAIN]) == 0
    assert json.loads((out / "config.json").read_text())["weighted"] is True
    # a demo result: its kept demos whole, the same samples as --episodes of them
    demo = tmp_path / "demo.json"
    demo.write_text(json.dumps(_result(bags, [], {ids[0]: False, ids[1]: True}, "demo")))
    (tmp_path / "ids.txt").write_text(ids[1] + "\n")
    for name, flag in (("a", ["--curation", str(demo)]),
                       ("b", ["--episodes", str(tmp_path / "ids.txt")])):
        assert cli(["train", "--bags", str(bags), *flag, "--out", str(tmp_path / name),
                    *TRAIN]) == 0
    a, b = (json.loads((tmp_path / n / "config.json").read_text()) for n in "ab")
    assert a["episodes"] == b["episodes"] == [ids[1]] and a["num_samples"] == b["num_samples"]
    wa, wb = (torch.load(tmp_path / n / "weights.pt", weights_only=True) for n in "ab")
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)


def test_frames_that_point_at_other_samples_are_refused(tmp_path: Path, capsys) -> None:
    bags = write_synthetic_dataset(tmp_path, "ds", per_task=1, length=30)
    episodes, _ = load_episodes(bags)
    eid = episodes[0].episode_id
    shifted = [Stretch(0, 10, True, 0.0, 5, 999), Stretch(10, 30, False)]
    result = tmp_path / "r.json"
    result.write_text(json.dumps(_result(bags, [DemoFrames(eid, 30, shifted)], {eid: True},
                                         "segment")))
    capsys.readouterr()
    assert cli(["train", "--bags", str(bags), "--curation", str(result), "--out",
                str(tmp_path / "c"), *TRAIN]) == 2
    assert "are not samples of the episode read now" in capsys.readouterr().out
