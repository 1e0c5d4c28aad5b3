"""Training (seeded, resumable), the train / eval CLI verbs and Wilson intervals."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from athena_ros.cli import main
from athena_ros.episodes import list_episodes, read_episode
from athena_ros.policy.config import TrainConfig
from athena_ros.policy.evaluate import wilson_interval
from athena_ros.policy.train import learning_rate, train_policy
from tests.policy_helpers import synthetic_episode, tiny_config, write_synthetic_dataset

EPISODES = [synthetic_episode(t, i, 20) for t in ("lift_left", "lift_right") for i in range(2)]


def _train(out: Path, steps: int, resume: bool = False, seed: int = 3):
    cfg = TrainConfig(
        steps=steps, batch_size=16, warmup_steps=2, checkpoint_every=3, seed=seed, threads=1
    )
    return train_policy(EPISODES, out, tiny_config(), cfg, resume=resume, progress=False)


def _weights(model) -> list[torch.Tensor]:
    return [p.detach().clone() for p in model.state_dict().values()]


def test_seeded_training_is_deterministic(tmp_path: Path) -> None:
    a, b = _weights(_train(tmp_path / "a", 6)), _weights(_train(tmp_path / "b", 6))
    c = _weights(_train(tmp_path / "c", 6, seed=4))
    assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))
    assert not all(torch.equal(x, y) for x, y in zip(a, c, strict=True))


def test_resume_equals_uninterrupted(tmp_path: Path) -> None:
    full = _weights(_train(tmp_path / "full", 6))
    _train(tmp_path / "part", 3)
    with pytest.raises(FileExistsError):
        _train(tmp_path / "part", 6)
    resumed = _weights(_train(tmp_path / "part", 6, resume=True))
    assert all(torch.equal(x, y) for x, y in zip(full, resumed, strict=True))
    config = json.loads((tmp_path / "part" / "config.json").read_text())
    assert config["step"] == 6 and len(config["episodes"]) == 4


def test_learning_rate_schedule() -> None:
    cfg = TrainConfig(steps=100, lr=1.0, warmup_steps=10, min_lr_ratio=0.1)
    assert learning_rate(0, cfg) == pytest.approx(0.1)
    assert learning_rate(9, cfg) == pytest.approx(1.0)
    assert learning_rate(100, cfg) == pytest.approx(0.1)
    assert learning_rate(30, cfg) > learning_rate(60, cfg)


def test_wilson_interval() -> None:
    assert wilson_interval(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(10, 10)[1] == pytest.approx(1.0)
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_train_and_eval_cli_on_tiny_dataset(tmp_path: Path, capsys) -> None:
    dataset = write_synthetic_dataset(tmp_path / "bags", "tiny", per_task=2, length=20)
    ids = tmp_path / "ids.txt"
    ids.write_text("# two of four\ndemo-lift_left-0000\ndemo-lift_right-0001\n")
    ckpt = tmp_path / "ckpt"
    rc = main(
        [
            "train",
            "--bags",
            str(dataset),
            "--episodes",
            str(ids),
            "--out",
            str(ckpt),
            "--preset",
            "tiny",
            "--steps",
            "4",
            "--batch-size",
            "8",
            "--horizon",
            "4",
            "--execute",
            "4",
            "--threads",
            "1",
            "--no-progress",
        ]
    )
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["episodes"] == 2 and summary["step"] == 4
    config = json.loads((ckpt / "config.json").read_text())
    assert config["episodes"] == ["demo-lift_left-0000", "demo-lift_right-0001"]

    out_json, rollouts = tmp_path / "eval.json", tmp_path / "bags" / "rollouts"
    rc = main(
        [
            "eval",
            "--checkpoint",
            str(ckpt),
            "--tasks",
            "lift_left",
            "lift_right",
            "--episodes",
            "1",
            "--workers",
            "2",
            "--json",
            str(out_json),
            "--save-rollouts",
            str(rollouts),
            "--no-progress",
        ]
    )
    assert rc == 0
    result = json.loads(out_json.read_text())
    assert set(result["tasks"]) == {"lift_left", "lift_right"}
    for row in result["tasks"].values():
        lo, hi = row["wilson95"]
        assert row["episodes"] == 1 and 0.0 <= lo <= row["success_rate"] <= hi <= 1.0
    assert 0.0 <= result["mean_success"] <= 1.0
    catalog = list_episodes(rollouts, verify=True)
    assert [(i.kind, i.ok) for i in catalog] == [("rollout", True)] * 2
    ep = read_episode(catalog[0].path)
    assert ep.label in ("success", "failure") and ep.length == 250
    assert ep.success == (result["tasks"][ep.task]["successes"] > 0)
