"""The weights' moving average (``TrainConfig.ema``): the recurrence by hand, resume, and the
checkpoint holding the average while the trained weights travel in the resume state."""

from __future__ import annotations

from pathlib import Path

import torch

from athena_ros.policy.checkpoint import load_policy, load_train_state
from athena_ros.policy.config import TrainConfig
from athena_ros.policy.train import train_policy, update_ema
from tests.policy_helpers import synthetic_episode, tiny_config

EPISODES = [synthetic_episode(t, i, 20) for t in ("lift_left", "lift_right") for i in range(2)]


def _train(out: Path, steps: int, ema: float, resume: bool = False):
    cfg = TrainConfig(steps=steps, batch_size=16, warmup_steps=2, checkpoint_every=3, seed=3,
                      threads=1, ema=ema)
    return train_policy(EPISODES, out, tiny_config(), cfg, resume=resume, progress=False)


def test_update_ema_by_hand():
    avg, cur = torch.nn.Linear(1, 1, bias=False), torch.nn.Linear(1, 1, bias=False)
    with torch.no_grad():
        avg.weight.fill_(1.0)
        cur.weight.fill_(3.0)
    update_ema(avg, cur, 0.99, step=0)  # warm-up: d = min(0.99, 1/10) = 0.1
    assert torch.allclose(avg.weight, torch.tensor([[0.1 * 1 + 0.9 * 3]]))
    update_ema(avg, cur, 0.5, step=1000)  # d = 0.5
    assert torch.allclose(avg.weight, torch.tensor([[0.5 * 2.8 + 0.5 * 3]]))


def test_ema_checkpoint_resumes_and_differs_from_the_trained_weights(tmp_path: Path):
    full = _train(tmp_path / "full", 6, 0.9)
    _train(tmp_path / "part", 3, 0.9)
    resumed = _train(tmp_path / "part", 6, 0.9, resume=True)
    for a, b in zip(full.state_dict().values(), resumed.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    saved = load_policy(tmp_path / "full").state_dict()
    assert all(torch.equal(v, saved[k]) for k, v in full.state_dict().items())
    raw = load_train_state(tmp_path / "full")["model"]
    plain = _train(tmp_path / "plain", 6, 0.0).state_dict()
    assert all(torch.equal(raw[k], plain[k]) for k in plain)  # the average does not steer
    assert not torch.equal(raw["out.weight"], saved["out.weight"])
