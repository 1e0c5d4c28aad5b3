"""Coverage reported and guarded: the share of parameters projected by module type, the names
left out, the warning below ``projection.min_coverage``, and the layers that cannot be
projected (applied functionally, tied) excluded with a warning instead of failing every
episode; plus the shipped config as the base of a partial one."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import pytest
import torch
import torch.nn.functional as F
import yaml
from torch import nn

from athena_ros.influence.config import InfluenceConfig, ProjectionConfig, shipped_path
from athena_ros.influence.featurize import KroneckerFeaturizer


@dataclass(frozen=True)
class Point:
    sample_id: str
    x: torch.Tensor
    y: torch.Tensor


class Net(nn.Module):
    """``fc`` called as a module; ``side`` applied functionally (F.linear on its weight) when
    ``functional``; ``out`` tied to ``fc`` (its weight reused transposed) when ``tied``;
    ``pos`` called once for the batch when ``shared``."""

    def __init__(self, functional: bool = False, tied: bool = False, shared: bool = False
                 ) -> None:
        super().__init__()
        self.functional, self.tied, self.shared = functional, tied, shared
        if shared:  # learned positions: one call for the whole batch, broadcast to each sample
            self.pos = nn.Embedding(4, 6)
        self.fc = nn.Linear(4, 6)
        self.side = nn.Linear(6, 6)
        self.out = nn.Linear(6, 1)
        self.norm = nn.LayerNorm(6)

    def forward(self, x):
        h = torch.tanh(self.fc(x))
        h = F.linear(h, self.side.weight, self.side.bias) if self.functional else self.side(h)
        h = self.norm(torch.tanh(h))
        if self.shared:
            h = h + self.pos(torch.arange(4)).sum(0)
        if self.tied:
            h = h + torch.tanh(h @ self.fc.weight)[:, :1]  # fc's weight used outside fc
        return self.out(h)[:, 0]


class Regression:
    noise_shape = ()

    def __init__(self, model):
        self.model = model

    def episode_samples(self, episode):
        return episode

    def collate(self, samples):
        return {"x": torch.stack([s.x for s in samples]), "y": torch.stack([s.y for s in samples])}

    def training_loss(self, batch, tau, eps):
        return (self.model(batch["x"]) - batch["y"]) ** 2

    def test_quantity(self, batch, tau, eps):
        return self.model(batch["x"]) ** 2


def points(n: int = 5) -> list[Point]:
    g = torch.Generator().manual_seed(0)
    return [Point(f"p{i}", torch.randn(4, generator=g, dtype=torch.float64),
                  torch.randn((), generator=g, dtype=torch.float64)) for i in range(n)]


def test_report_by_type_and_names() -> None:
    model = Net().double()
    feat = KroneckerFeaturizer(model, ProjectionConfig(k_in=2, k_out=2))
    r = feat.report
    linear = sum(p.numel() for m in (model.fc, model.side, model.out) for p in m.parameters())
    assert r["by_type"]["Linear"] == {"projected": linear, "total": linear}
    assert r["by_type"]["LayerNorm"] == {"projected": 0, "total": 12}
    assert r["not_projected"] == ["norm.weight", "norm.bias"]
    assert r["share"] == pytest.approx(linear / (linear + 12))
    assert r["share"] < 0.9 and "norm.weight, norm.bias" in r["warning"]


def test_below_min_coverage_warns_naming_what_is_left_out(caplog) -> None:
    model = Net().double()
    cfg = ProjectionConfig(k_in=2, k_out=2, exclude=["fc", "side"], min_coverage=0.9)
    with caplog.at_level(logging.WARNING, logger="athena_ros.influence.featurize"):
        feat = KroneckerFeaturizer(model, cfg)
    r = feat.report
    assert r["share"] < 0.9
    assert "below projection.min_coverage 90%" in r["warning"]
    assert "fc.weight" in r["warning"] and "side.bias" in r["warning"]
    assert r["warning"] in caplog.text
    # At the threshold it is quiet.
    quiet = KroneckerFeaturizer(model, ProjectionConfig(k_in=2, k_out=2, min_coverage=0.5))
    assert not quiet.report["warning"]


@pytest.mark.parametrize(("net", "culprit"), [(Net(functional=True), "side"),
                                             (Net(tied=True), "fc"), (Net(shared=True), "pos")])
def test_unprojectable_layer_is_excluded_with_a_warning(net, culprit, caplog) -> None:
    model = net.double()
    adapter = Regression(model)
    feat = KroneckerFeaturizer(model, ProjectionConfig(k_in=2, k_out=2))
    assert culprit in [layer.name for layer in feat.layers]
    with caplog.at_level(logging.WARNING, logger="athena_ros.influence.featurize"):
        bad = feat.check(adapter, points(3), 1, 0)
    assert list(bad) == [culprit]
    assert f"layer {culprit} excluded from the projection" in caplog.text
    assert culprit not in [layer.name for layer in feat.layers]
    assert feat.report["excluded"] == bad and f"{culprit}.weight" in feat.report["not_projected"]
    assert feat.feature_dim == 4 * len(feat.layers)
    # Features of the others are computed for every sample (no episode refused), and are
    # each sample's own projected gradient.
    pts = points()
    phi = feat.features(adapter, pts, "training_loss", 1, 0)
    assert phi.shape == (5, feat.feature_dim)
    for k, p in enumerate(pts):
        model.zero_grad()
        adapter.training_loss(adapter.collate([p]), None, None).sum().backward()
        ref = torch.cat([torch.cat([layer.module.weight.grad, layer.module.bias.grad[:, None]],
                                   1).T.reshape(-1) @ torch.kron(layer.p_in, layer.p_out)
                         for layer in feat.layers])
        torch.testing.assert_close(phi[k], ref)


def test_unchecked_functional_layer_names_the_fix() -> None:
    model = Net(functional=True).double()
    feat = KroneckerFeaturizer(model, ProjectionConfig(k_in=2, k_out=2))
    with pytest.raises(ValueError, match=r"\['side'\] were not called as modules.*"
                                         "projection.exclude of the influence config"):
        feat.features(Regression(model), points(2), "training_loss", 1, 0)


def test_partial_config_overlays_the_shipped_one(tmp_path) -> None:
    shipped = yaml.safe_load(shipped_path().read_text())
    part = tmp_path / "one_key.yaml"
    part.write_text(yaml.safe_dump({"projection": {"k_in": 7}}))
    cfg = InfluenceConfig.from_yaml(part)
    assert cfg.projection.k_in == 7
    assert cfg.projection.k_out == shipped["projection"]["k_out"]
    # The keys where the shipped file and the dataclass defaults differ come from the file.
    assert cfg.featurize.test_quantity == shipped["featurize"]["test_quantity"] \
        != InfluenceConfig().featurize.test_quantity
    assert cfg.mii.returns == shipped["mii"]["returns"] != InfluenceConfig().mii.returns
    assert InfluenceConfig.shipped() == InfluenceConfig.from_yaml(shipped_path())
    assert cfg == InfluenceConfig.from_dict({**yaml.safe_load(shipped_path().read_text()),
                                             "projection": {**shipped["projection"],
                                                            "k_in": 7}})
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"projection": {"k_inn": 7}}))
    with pytest.raises(ValueError, match="k_inn"):
        InfluenceConfig.from_yaml(bad)


def test_load_config_without_a_file_is_the_shipped_one(tmp_path, monkeypatch) -> None:
    from athena_ros.curation.launch import load_config

    monkeypatch.chdir(tmp_path)  # no config/influence.yaml here
    assert load_config(None) == InfluenceConfig.shipped()
    assert load_config("", fallback=None) == InfluenceConfig.shipped()
