"""Influence at a fine-tuned theta* (paper §3) against brute-force retraining, on a tiny case.

A small tanh network is pretrained on one input region (the base), then fine-tuned from the
base on another (theta*, the nearby minimum of the fine-tuning loss). The true effect of
upweighting fine-tuning sample k on a test loss is found by re-solving the fine-tuning problem
from the base with that sample's weight raised. The engine's scores, with features at theta*
and the Hessian fitted on the fine-tuning data's features (the fine-tuning loss's), must rank
the samples as that effect does; at the base's weights, or with the pretraining data's
Hessian, they do not.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.stats
import torch

from athena_ros.influence.config import FeaturizeConfig, HessianConfig, ProjectionConfig
from athena_ros.influence.featurize import KroneckerFeaturizer, featurize_episodes
from athena_ros.influence.rta import fit_hessian
from athena_ros.influence.store import FeatureStore
from tests.influence_helpers import Point, SquaredLossAdapter

D = 2  # inputs and hidden units: every layer is D x D or D x 1, projected without loss


class Problem:
    """The network as a function of its flat parameter vector, and exact weighted solves."""

    def __init__(self) -> None:
        self.model = torch.nn.Sequential(torch.nn.Linear(D, D, bias=False), torch.nn.Tanh(),
                                         torch.nn.Linear(D, 1, bias=False)).double()
        self.shapes = [(n, p.shape) for n, p in self.model.named_parameters()]

    def params(self, v: torch.Tensor) -> dict[str, torch.Tensor]:
        out, i = {}, 0
        for name, shape in self.shapes:
            k = int(np.prod(shape))
            out[name] = v[i:i + k].reshape(shape)
            i += k
        return out

    def predict(self, v: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        return torch.func.functional_call(self.model, self.params(v), (x,))[:, 0]

    def loss(self, v, x, y, w) -> torch.Tensor:
        return (w * 0.5 * (self.predict(v, x) - y) ** 2).sum()

    def solve(self, start: torch.Tensor, x, y, w) -> torch.Tensor:
        """The minimum reached from ``start`` (Levenberg-Marquardt to machine precision)."""
        v, mu, current = start.clone(), 1.0, self.loss(start, x, y, w)
        for _ in range(300):
            g = torch.func.grad(self.loss)(v, x, y, w)
            h = torch.func.hessian(self.loss)(v, x, y, w)
            step = torch.linalg.solve(h + mu * torch.eye(len(v), dtype=v.dtype), g)
            new = self.loss(v - step, x, y, w)
            if new <= current:
                v, current, mu = v - step, new, mu / 10
                if step.norm() < 1e-14:
                    break
            else:
                mu *= 10
        return v

    def load(self, v: torch.Tensor) -> None:
        with torch.no_grad():
            for p, value in zip(self.model.parameters(), self.params(v).values(), strict=True):
                p.copy_(value)


def _scores(problem: Problem, at: torch.Tensor, train: list[Point], fit: list[Point],
            test: Point, root: Path) -> np.ndarray:
    """The engine's scores of ``train`` for ``test`` with features at ``at`` and the Hessian
    fitted on ``fit``'s features."""
    problem.load(at)
    adapter = SquaredLossAdapter(problem.model)
    proj = ProjectionConfig(k_in=D, k_out=D, seed=2)
    feat_cfg = FeaturizeConfig(num_draws=1, batch_size=64, dtype="float64")
    feat = KroneckerFeaturizer(problem.model, proj)
    store = FeatureStore(root, "tanh", "training_loss", proj, feat_cfg, feat.feature_dim)
    featurize_episodes(adapter, [("train", train), ("fit", fit)], "training_loss", store, feat,
                       feat_cfg)
    phi_te = feat.features(adapter, [test], "test_quantity", 1, 0).numpy()
    hess = fit_hessian(lambda: store.iter_blocks(["fit"], 50),
                       HessianConfig(method="dense", damping_scale=1e-6, dtype="float64"))
    return hess.score(phi_te, store.rows("train"))[0]


def test_influence_at_the_fine_tuned_theta_matches_retraining_from_the_base(tmp_path) -> None:
    torch.set_num_threads(1)
    rng = np.random.default_rng(1)
    problem = Problem()
    truth = torch.tensor(rng.standard_normal(6))

    def draw(n: int, shift: float) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.tensor(rng.standard_normal((n, D)) + shift)
        return x, problem.predict(truth, x) + 0.1 * torch.tensor(rng.standard_normal(n))

    x_pre, y_pre = draw(400, 2.0)  # the pretraining corpus
    x_ft, y_ft = draw(150, -0.5)  # the fine-tuning pool, elsewhere
    base = problem.solve(0.5 * torch.tensor(rng.standard_normal(6)), x_pre, y_pre,
                         torch.ones(len(x_pre)))
    n = len(x_ft)
    theta = problem.solve(base, x_ft, y_ft, torch.ones(n))  # fine-tuned from the base
    x_te = torch.tensor(rng.standard_normal((1, D)) - 0.5)
    y_te = problem.predict(truth, x_te)

    def test_loss(v: torch.Tensor) -> float:
        return float(0.5 * ((problem.predict(v, x_te) - y_te) ** 2).sum())

    step = 1e-5
    effect = np.array([
        (test_loss(problem.solve(theta, x_ft, y_ft, 1 + step * torch.eye(n)[k]))
         - test_loss(theta)) / step for k in range(n)])
    # the retraining converged: its effects are the exact first-order ones at theta*
    hessian = torch.func.hessian(problem.loss)(theta, x_ft, y_ft, torch.ones(n))
    grads = torch.stack([torch.func.grad(problem.loss)(theta, x_ft[k:k + 1], y_ft[k:k + 1],
                                                        torch.ones(1)) for k in range(n)])
    exact = -(torch.func.grad(lambda v: 0.5 * ((problem.predict(v, x_te) - y_te) ** 2).sum())(
        theta) @ torch.linalg.solve(hessian, grads.T)).numpy()
    assert scipy.stats.spearmanr(exact, effect)[0] >= 0.99

    train = [Point(f"ft:{i}", x_ft[i], y_ft[i]) for i in range(n)]
    pre = [Point(f"pre:{i}", x_pre[i], y_pre[i]) for i in range(len(x_pre))]
    test = Point("te", x_te[0], y_te[0])

    def rho(at, fit, name) -> float:
        psi = _scores(problem, at, train, fit, test, tmp_path / name)
        return scipy.stats.spearmanr(psi, -effect)[0]  # a helpful sample lowers the test loss

    at_theta = rho(theta, train, "theta")
    assert at_theta >= 0.9, at_theta
    # the case tells the right place from the wrong ones
    assert rho(base, train, "base") <= at_theta - 0.3
    assert rho(theta, pre, "pretraining_hessian") <= at_theta - 0.1


@pytest.fixture(autouse=True)
def _double():
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(previous)
