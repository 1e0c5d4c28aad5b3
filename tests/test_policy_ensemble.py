"""Cheap ensembles from one base: ``train --init BASE --members K`` trains K fine-tunes from the
same start (one training seed each) and the influence config that averages them;
``--trainable`` fine-tunes only the named layers (a last-layers head), the rest stay the
base's exactly."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import yaml

from athena_ros.cli import main
from athena_ros.influence.config import InfluenceConfig
from athena_ros.policy.base import build_base, load_recipe
from athena_ros.policy.checkpoint import read_config
from tests.test_policy_base import TINY


def _state(directory: Path) -> dict[str, torch.Tensor]:
    return torch.load(directory / "weights.pt", map_location="cpu", weights_only=True)


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("ensemble")
    (root / "recipe.yaml").write_text(yaml.safe_dump(TINY))
    built = build_base(load_recipe(root / "recipe.yaml"), root / "cache", progress=False).path
    (corpus,) = (root / "cache" / "corpora").iterdir()
    return built, corpus


def _train(corpus: Path, out: Path, *extra: str) -> int:
    return main(["train", "--bags", str(corpus), "--out", str(out), "--steps", "4",
                 "--batch-size", "8", "--seed", "5", "--no-progress", *extra])


def test_members_are_short_fine_tunes_of_one_base_averaged_by_the_config(base, tmp_path) -> None:
    path, corpus = base
    out = tmp_path / "ens"
    assert _train(corpus, out, "--init", str(path), "--members", "3") == 0
    members = [out, out / "members" / "seed6", out / "members" / "seed7"]
    assert [read_config(m)["train"]["seed"] for m in members] == [5, 6, 7]
    assert all(read_config(m)["lineage"]["base"] == path.name for m in members)
    states = [_state(m) for m in members]
    assert not all(torch.equal(states[0][k], states[1][k]) for k in states[0])  # other seeds
    cfg = InfluenceConfig.from_yaml(out / "ensemble.yaml")  # overlays the shipped config
    assert cfg.ensemble.policies == [str(m.resolve()) for m in members[1:]]
    assert cfg.ensemble.checkpoints == InfluenceConfig.from_yaml(
        Path(__file__).parents[1] / "config" / "influence.yaml").ensemble.checkpoints


def test_a_head_trains_only_its_layers(base, tmp_path) -> None:
    path, corpus = base
    out = tmp_path / "head"
    assert _train(corpus, out, "--init", str(path), "--trainable", "out.*, blocks.0.fc2.*") == 0
    before, after = _state(path), _state(out)
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed == {"out.weight", "out.bias", "blocks.0.fc2.weight", "blocks.0.fc2.bias"}
    assert read_config(out)["train"]["trainable"] == ["out.*", "blocks.0.fc2.*"]


def test_a_pattern_that_matches_nothing_is_refused(base, tmp_path, capsys) -> None:
    path, corpus = base
    assert _train(corpus, tmp_path / "none", "--init", str(path), "--trainable", "head.*") == 2
    assert "matches no parameter" in capsys.readouterr().out
