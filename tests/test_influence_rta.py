"""RTA (Eq. 6) against the dense damped inverse (Eq. 3), streaming, damping rule, bad input."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.stats

from athena_ros.influence.config import HessianConfig
from athena_ros.influence.rta import array_blocks, fit_dense, fit_rta


def _decaying(n: int, p: int, seed: int, decay: float = 4.0) -> tuple[np.ndarray, np.ndarray]:
    """Rows with spectrum s_k = exp(-k / decay) in a random basis (train, test)."""
    rng = np.random.default_rng(seed)
    basis, _ = np.linalg.qr(rng.standard_normal((p, p)))
    spec = np.exp(-np.arange(p) / decay)
    g = (rng.standard_normal((n, p)) * spec) @ basis.T
    te = (rng.standard_normal((20, p)) * spec) @ basis.T
    return g, te


def _cfg(**kw) -> HessianConfig:
    return HessianConfig(dtype="float64", **kw)


def test_full_rank_rta_equals_dense_inverse():
    rng = np.random.default_rng(0)
    g = rng.standard_normal((200, 24)) @ np.diag(np.linspace(0.2, 3, 24))
    te, tr = rng.standard_normal((5, 24)), g[:30]
    dense = fit_dense(array_blocks(g, 37), _cfg()).score(te, tr)
    rta = fit_rta(array_blocks(g, 37), _cfg(rank=24, power_iters=0)).score(te, tr)
    np.testing.assert_allclose(rta, dense, rtol=1e-4, atol=1e-4 * np.abs(dense).max())


def test_truncated_rta_ranks_like_dense_and_complement_is_closer():
    g, te = _decaying(400, 64, seed=1)
    tr = g[:200]
    dense = fit_dense(array_blocks(g, 64), _cfg()).score(te, tr)
    plain = fit_rta(array_blocks(g, 64), _cfg(rank=16)).score(te, tr)
    compl = fit_rta(array_blocks(g, 64), _cfg(rank=16, complement=True)).score(te, tr)
    rho_plain = scipy.stats.spearmanr(plain.ravel(), dense.ravel())[0]
    rho_compl = scipy.stats.spearmanr(compl.ravel(), dense.ravel())[0]
    assert rho_plain >= 0.9, rho_plain
    assert rho_compl >= rho_plain
    err = lambda s: np.linalg.norm(s - dense) / np.linalg.norm(dense)  # noqa: E731
    assert err(compl) <= err(plain)


def test_complement_is_exact_when_rank_covers_the_data():
    rng = np.random.default_rng(2)
    g = rng.standard_normal((300, 6)) @ rng.standard_normal((6, 40))  # rank 6 in P = 40
    te = rng.standard_normal((4, 6)) @ rng.standard_normal((6, 40))
    dense = fit_dense(array_blocks(g, 50), _cfg()).score(te, g[:10])
    compl = fit_rta(array_blocks(g, 50), _cfg(rank=6, complement=True)).score(te, g[:10])
    np.testing.assert_allclose(compl, dense, rtol=1e-6, atol=1e-9)


def test_streaming_block_size_does_not_change_the_result():
    g, te = _decaying(150, 32, seed=3)
    a = fit_rta(array_blocks(g, 150), _cfg(rank=8)).score(te, g[:5])
    b = fit_rta(array_blocks(g, 7), _cfg(rank=8)).score(te, g[:5])
    np.testing.assert_allclose(a, b, rtol=1e-8)


def test_damping_rule_and_override():
    g, _ = _decaying(100, 16, seed=4)
    expect = 0.1 * np.sum(g**2) / 16
    assert fit_dense(array_blocks(g, 30), _cfg()).damping == pytest.approx(expect)
    assert fit_rta(array_blocks(g, 30), _cfg(rank=4)).damping == pytest.approx(expect)
    assert fit_rta(array_blocks(g, 30), _cfg(rank=4, damping=2.5)).damping == 2.5
    with pytest.raises(ValueError, match="damping must be positive"):
        fit_dense(array_blocks(g, 30), _cfg(damping=0.0))


def test_singular_values_match_numpy():
    g, _ = _decaying(300, 32, seed=5)
    rta = fit_rta(array_blocks(g, 64), _cfg(rank=5, power_iters=2))
    np.testing.assert_allclose(rta.singular_values, np.linalg.svd(g, compute_uv=False)[:5],
                               rtol=1e-6)


def test_rank_larger_than_data_is_a_clear_error():
    g = np.random.default_rng(6).standard_normal((10, 20))
    with pytest.raises(ValueError, match=r"larger than the data allows.*N=10"):
        fit_rta(array_blocks(g, 4), _cfg(rank=15))
    with pytest.raises(ValueError, match=r"rank r=21 must be in \[1, P=20\]"):
        fit_rta(array_blocks(g, 4), _cfg(rank=21))


def test_non_finite_rows_are_named():
    g = np.random.default_rng(7).standard_normal((30, 8))
    g[17, 3] = np.nan
    for fit in (fit_dense, lambda b, c: fit_rta(b, c)):
        with pytest.raises(FloatingPointError, match="row 17"):
            fit(array_blocks(g, 5), _cfg(rank=2))
    g[17, 3] = np.inf
    with pytest.raises(FloatingPointError, match="NaN/Inf"):
        fit_dense(array_blocks(g, 5), _cfg())
