"""Config: one dataclass per stage, help on every field, loadable from config/influence.yaml."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from athena_ros.influence.config import InfluenceConfig

YAML = Path(__file__).resolve().parents[1] / "config" / "influence.yaml"


def test_every_field_has_help():
    for stage in dataclasses.fields(InfluenceConfig):
        assert stage.metadata.get("help"), stage.name
        for f in dataclasses.fields(stage.default_factory):
            assert f.metadata.get("help"), f"{stage.name}.{f.name}"


def test_yaml_loads_into_the_dataclasses_and_sets_every_field():
    cfg = InfluenceConfig.from_yaml(YAML)
    assert cfg.hessian.method == "rta" and cfg.hessian.damping is None
    assert cfg.projection.layers == ["*"] and cfg.mii.epsilon == pytest.approx(1e-3)
    import yaml

    raw = yaml.safe_load(YAML.read_text())
    for stage in dataclasses.fields(InfluenceConfig):
        names = {f.name for f in dataclasses.fields(stage.default_factory)}
        assert set(raw[stage.name]) == names, stage.name


def test_unknown_keys_are_errors():
    with pytest.raises(ValueError, match="unknown config section 'hesian'"):
        InfluenceConfig.from_dict({"hesian": {}})
    with pytest.raises(ValueError, match=r"\['rnk'\] in config section 'hessian'"):
        InfluenceConfig.from_dict({"hessian": {"rnk": 3}})
    assert InfluenceConfig.from_dict({"hessian": {"rank": 3}}).hessian.rank == 3
