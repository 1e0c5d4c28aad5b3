"""Policy model, flow objectives, checkpoints."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from athena_ros.policy.checkpoint import CheckpointError, load_policy, save_checkpoint
from athena_ros.policy.config import PRESETS, PolicyConfig
from athena_ros.policy.flow import flow_matching_loss, square_flow
from athena_ros.policy.model import FlowMatchingPolicy, linear_fraction
from tests.policy_helpers import TASK_NAMES, tiny_config


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_presets_are_linear(preset: str) -> None:
    model = FlowMatchingPolicy(PolicyConfig(tasks=TASK_NAMES, **PRESETS[preset]))
    assert linear_fraction(model) >= 0.95
    if preset == "large":
        assert sum(p.numel() for p in model.parameters()) >= 20_000_000


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="execute"):
        PolicyConfig(tasks=("a",), horizon=5, execute=6)
    with pytest.raises(ValueError, match="tasks"):
        FlowMatchingPolicy(PolicyConfig())
    assert PolicyConfig.from_dict(tiny_config().to_dict()) == tiny_config()


def _batch(model: FlowMatchingPolicy, b: int = 3) -> dict[str, torch.Tensor]:
    c = model.config
    return {
        "obs": torch.randn(b, c.obs_dim),
        "task": model.task_onehot([TASK_NAMES[i % 2] for i in range(b)]),
        "actions": torch.randn(b, c.horizon, c.action_dim),
    }


def test_flow_objectives_match_definition() -> None:
    torch.manual_seed(0)
    model = FlowMatchingPolicy(tiny_config())
    batch = _batch(model)
    tau, eps = torch.rand(3, 5), torch.randn(3, 5, 4, 14)
    loss, sf = flow_matching_loss(model, batch, tau, eps), square_flow(model, batch, tau, eps)
    assert loss.shape == sf.shape == (3,)
    for b in range(3):
        ls, ss = [], []
        for m in range(5):
            t = tau[b, m]
            x = t * eps[b, m] + (1 - t) * batch["actions"][b]
            v = model(x[None], batch["obs"][b : b + 1], batch["task"][b : b + 1], t[None])[0]
            ls.append(((v - (eps[b, m] - batch["actions"][b])) ** 2).sum())
            ss.append((v**2).sum())
        torch.testing.assert_close(loss[b], torch.stack(ls).mean())
        torch.testing.assert_close(sf[b], torch.stack(ss).mean())


def test_sample_shape_and_task_vocabulary() -> None:
    model = FlowMatchingPolicy(tiny_config())
    out = model.sample(torch.randn(2, 35), model.task_onehot(list(TASK_NAMES)))
    assert out.shape == (2, 4, 14) and torch.isfinite(out).all()
    with pytest.raises(ValueError, match="not in the policy's tasks"):
        model.task_onehot(["juggle"])


def test_checkpoint_round_trip(tmp_path: Path) -> None:
    torch.manual_seed(1)
    model = FlowMatchingPolicy(tiny_config())
    model.set_normalization(torch.rand(35), torch.rand(35) + 0.5, torch.rand(14), torch.rand(14))
    save_checkpoint(tmp_path / "ck", model, {"step": 0})
    loaded = load_policy(tmp_path / "ck")
    for (k, a), (k2, b) in zip(
        model.state_dict().items(), loaded.state_dict().items(), strict=True
    ):
        assert k == k2
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert json.loads((tmp_path / "ck" / "config.json").read_text())["policy"]["tasks"] == list(
        TASK_NAMES
    )
    torch.load(tmp_path / "ck" / "weights.pt", weights_only=True)


def test_checkpoint_wrong_shape_names_file(tmp_path: Path) -> None:
    save_checkpoint(tmp_path / "ck", FlowMatchingPolicy(tiny_config(hidden=16)), {})
    config = json.loads((tmp_path / "ck" / "config.json").read_text())
    config["policy"]["hidden"] = 24
    (tmp_path / "ck" / "config.json").write_text(json.dumps(config))
    weights = tmp_path / "ck" / "weights.pt"
    with pytest.raises(CheckpointError, match=f"{weights}.*size mismatch"):
        load_policy(tmp_path / "ck")
    weights.write_bytes(b"not a torch file")
    with pytest.raises(CheckpointError, match=str(weights)):
        load_policy(tmp_path / "ck")
    with pytest.raises(CheckpointError, match="config.json"):
        load_policy(tmp_path / "missing")
