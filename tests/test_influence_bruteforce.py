"""Brute force: ridge regression retrained with one sample upweighted vs the influence scores.

Predicted influence ``psi = phi_te^T (G^T G + lambda I)^-1 phi_tr`` (Eq. 3, and RTA Eq. 6
with r = P) from the engine's Kronecker features must rank training samples like the true
first-order effect of upweighting them, ``-d f_te / d eps``, computed by re-solving.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.stats
import torch

from athena_ros.influence.config import FeaturizeConfig, HessianConfig, ProjectionConfig
from athena_ros.influence.featurize import KroneckerFeaturizer, featurize_episodes
from athena_ros.influence.rta import fit_hessian
from athena_ros.influence.store import FeatureStore
from tests.influence_helpers import Point, SquaredLossAdapter

ALPHA = 1.0  # ridge penalty (alpha / 2) ||w||^2


@pytest.mark.parametrize("method", ["dense", "rta"])
def test_influence_ranks_match_retraining(tmp_path, method):
    rng = np.random.default_rng(0)
    n, d = 300, 4
    x = rng.standard_normal((n, d)) * [1.0, 2.0, 0.5, 1.5]
    y = x @ np.array([1.0, -2.0, 0.5, 3.0]) + 0.5 * rng.standard_normal(n)
    x_te, y_te = rng.standard_normal(d), 1.0

    def solve(weights):
        h = (x * weights[:, None]).T @ x + ALPHA * np.eye(d)
        return np.linalg.solve(h, (x * weights[:, None]).T @ y)

    w_star = solve(np.ones(n))
    f = lambda w: 0.5 * (x_te @ w - y_te) ** 2  # noqa: E731
    step = 1e-4
    effect = np.array([(f(solve(np.ones(n) + step * np.eye(n)[k])) - f(w_star)) / step
                       for k in range(n)])

    model = torch.nn.Linear(d, 1, bias=False).double()
    with torch.no_grad():
        model.weight.copy_(torch.from_numpy(w_star)[None])
    adapter = SquaredLossAdapter(model)
    pts = [Point(f"tr:{i}", torch.from_numpy(x[i]), torch.tensor(y[i])) for i in range(n)]
    proj = ProjectionConfig(k_in=d, k_out=1, seed=2)
    feat_cfg = FeaturizeConfig(num_draws=1, batch_size=64, dtype="float64")
    feat = KroneckerFeaturizer(model, proj)
    store = FeatureStore(tmp_path, "ridge", "training_loss", proj, feat_cfg, feat.feature_dim)
    featurize_episodes(adapter, [("train", pts)], "training_loss", store, feat, feat_cfg)
    phi_te = feat.features(adapter, [Point("te", torch.from_numpy(x_te), torch.tensor(y_te))],
                           "test_quantity", 1, 0).numpy()
    hess = fit_hessian(lambda: store.iter_blocks(["train"], 50),
                       HessianConfig(method=method, rank=d, damping_scale=1e-3, dtype="float64"))
    psi = hess.score(phi_te, store.rows("train"))[0]
    rho = scipy.stats.spearmanr(psi, -effect)[0]
    assert rho >= 0.9, rho
