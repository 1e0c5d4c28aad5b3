"""``bench.curvature``: the variants compared (the shipped RTA among them), the identity's
scores, the RTA with the complement against the dense inverse on one small case, and the
table (hand-made inputs, no policy)."""

from __future__ import annotations

import numpy as np
import pytest

from athena_ros.bench.curvature import SHIPPED, Identity, markdown, variants
from athena_ros.influence.config import HessianConfig
from athena_ros.influence.rta import array_blocks, fit_hessian


def test_variants_cover_ranks_dampings_complement_dense_and_identity() -> None:
    v = variants([32, 128], [0.01, 0.1], dense=True)
    assert SHIPPED in v and v[SHIPPED] == {"method": "rta", "rank": 128, "damping_scale": 0.1}
    assert v["rta+compl_r32_d0.01"]["complement"] is True
    assert v["dense_d0.1"] == {"method": "dense", "damping_scale": 0.1}
    assert v["identity"] == {"method": "identity"}
    assert len(v) == 1 + 2 * 2 * 2 + 2
    assert not any(k.startswith("dense") for k in variants([8], [0.1], dense=False))


def test_identity_is_the_plain_dot_product() -> None:
    rng = np.random.default_rng(0)
    te, tr = rng.normal(size=(3, 5)), rng.normal(size=(4, 5))
    assert np.allclose(Identity().score(te, tr), te @ tr.T)


@pytest.mark.parametrize("scale", [0.01, 1.0])
def test_the_complement_matches_the_dense_inverse_once_r_covers_the_data(scale: float) -> None:
    rng = np.random.default_rng(1)
    g = rng.normal(size=(60, 6)) @ rng.normal(size=(6, 20))  # rank 6 in P = 20
    te = rng.normal(size=(3, 20))
    common = {"damping_scale": scale, "dtype": "float64", "oversampling": 4}
    dense = fit_hessian(array_blocks(g, 16), HessianConfig(method="dense", **common))
    compl = fit_hessian(array_blocks(g, 16), HessianConfig(rank=6, complement=True, **common))
    plain = fit_hessian(array_blocks(g, 16), HessianConfig(rank=6, **common))
    ref = dense.score(te, g[:10])
    assert np.allclose(compl.score(te, g[:10]), ref, rtol=1e-6, atol=1e-8)
    assert not np.allclose(plain.score(te, te), dense.score(te, te))  # te leaves span(V_r)


def test_the_table_has_a_row_per_variant_and_a_column_per_seed() -> None:
    row = {"athena": {"all": 0.7, "blind": 0.6}, "global": {"all": 0.5, "blind": 0.4},
           "meta": {"cpu": 2.0}, f"spearman_vs_{SHIPPED}": 1.0}
    results = [{"variants": {SHIPPED: row, "identity": row}}] * 2
    text = markdown(results)
    assert f"| {SHIPPED} | 0.70 / 0.70 (mean 0.70, worst 0.70) | 0.60 / 0.60 (mean 0.60" in text
    assert text.count("\n") == 3


def test_one_fit_per_rank_serves_every_damping_and_the_complement() -> None:
    from types import SimpleNamespace

    from athena_ros.bench.curvature import _hessian
    from athena_ros.influence.config import InfluenceConfig

    rng = np.random.default_rng(2)
    g = rng.normal(size=(80, 24)).astype(np.float32)
    train = SimpleNamespace(feature_dim=24,
                            iter_blocks=lambda ids, rows: iter([g[:40], g[40:]]))
    feats = SimpleNamespace(train=train, demo_ids=["a"])
    cfg = InfluenceConfig()
    fits: dict = {}
    te = rng.normal(size=(2, 24))
    for scale, compl in ((0.1, False), (1.0, True), (0.01, False)):
        over = {"method": "rta", "rank": 8, "damping_scale": scale, "complement": compl}
        shared = _hessian(cfg, over, feats, fits)
        fresh = _hessian(cfg, over, feats, {})
        assert shared.damping == pytest.approx(fresh.damping)
        assert np.allclose(shared.score(te, g[:5]), fresh.score(te, g[:5]), rtol=1e-5)
    assert list(fits) == [8]


def test_several_seeds_add_the_mean_and_the_worst() -> None:
    def row(x: float) -> dict:
        return {"athena": {"all": x, "blind": x}, "global": {"all": x, "blind": x},
                "meta": {"cpu": 1.0}}

    text = markdown([{"variants": {"identity": row(0.6)}}, {"variants": {"identity": row(0.8)}}])
    assert "0.60 / 0.80 (mean 0.70, worst 0.60)" in text
