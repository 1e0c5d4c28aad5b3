"""The offline scorers (jerk, SPARC, action outliers) and self-influence against hand-computed
values and cases with a known answer."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.integrate
import torch

from athena_ros.curation import outlier, smoothness
from athena_ros.influence.config import (
    FeaturizeConfig,
    HessianConfig,
    InfluenceConfig,
    ProjectionConfig,
    StoreConfig,
)
from athena_ros.influence.dense import dense_features
from athena_ros.influence.featurize import KroneckerFeaturizer
from athena_ros.influence.self_influence import compute_self_influence
from athena_ros.sim.experts import Segment, interpolate
from tests.influence_helpers import Point, SquaredLossAdapter


def _demos(n: int, seed: int, dims: int = 14) -> list[np.ndarray]:
    """Minimum-jerk demos through waypoints that vary along a 2-D latent (like a cube's xy)."""
    rng = np.random.default_rng(seed)
    base = rng.uniform(-1.0, 1.0, size=(6, dims))
    basis = rng.standard_normal((2, dims)) * 0.15
    out = []
    for _ in range(n):
        latent = rng.uniform(-1.0, 1.0, size=2)
        segs = [Segment("move", 30, w + latent @ basis) for w in base]
        out.append(interpolate(np.zeros(dims), segs))
    return out


def test_jerk_is_the_mean_squared_third_difference():
    t = np.arange(10, dtype=np.float64)
    a = np.zeros((10, 14))
    a[:, 0] = t**3  # third difference 6 everywhere
    assert smoothness.jerk(a, np.ones(14)) == pytest.approx(36.0 / 14)
    assert smoothness.jerk(a, np.full(14, 2.0)) == pytest.approx(36.0 / 14 / 4)  # scale^-2


def test_sparc_of_a_gaussian_speed_profile_matches_its_analytic_spectrum():
    """v(t) = exp(-t^2 / 2 s^2) has |V(f)| / |V(0)| = exp(-2 pi^2 s^2 f^2): the arc length of
    that curve up to where it falls to the threshold, frequencies scaled by that band."""
    s, hz = 0.1, 50.0
    t = np.arange(-2.0, 2.0, 1 / hz)
    fc = np.sqrt(np.log(1 / smoothness.SPARC_AMPLITUDE) / (2 * np.pi**2 * s**2))
    assert fc < smoothness.SPARC_CUTOFF_HZ

    def integrand(f: float) -> float:
        slope = -4 * np.pi**2 * s**2 * f * np.exp(-2 * np.pi**2 * s**2 * f**2)
        return np.sqrt((1 / fc) ** 2 + slope**2)

    expected = -scipy.integrate.quad(integrand, 0.0, fc)[0]
    assert smoothness.sparc(np.exp(-(t**2) / (2 * s**2)), hz) == pytest.approx(expected, abs=5e-3)
    assert smoothness.sparc(np.zeros(20)) == 0.0


@pytest.mark.parametrize("amplitude", [0.01, 0.05])
def test_a_demo_with_tremor_scores_worst_on_smoothness(amplitude):
    demos = _demos(8, seed=1) + _demos(8, seed=2)
    tasks = ["a"] * 8 + ["b"] * 8
    rng = np.random.default_rng(3)
    t = np.arange(len(demos[11])) / 50.0
    tremor = amplitude * np.sin(2 * np.pi * 5.0 * t)[:, None] * rng.uniform(0.5, 1.0, 14)
    demos[11] = demos[11] + tremor  # 5 Hz physiological tremor, 1% / 5% of the range
    jerk = smoothness.jerk_scores(demos, tasks)
    assert int(np.argmin(jerk)) == 11
    assert abs(np.median(jerk[:8])) < 1e-12  # per task: the median demo scores 0
    sparc = smoothness.sparc_scores(demos, tasks)
    # SPARC sees strong tremor only: a weak one keeps the speed off 0 between the motions,
    # which its normalized spectrum reads as smoother (the module's docstring)
    assert (int(np.argmin(sparc)) == 11) == (amplitude >= 0.05)


def test_mahalanobis_and_the_ppca_scatter_by_hand():
    d2 = outlier.mahalanobis_sq(np.array([[3.0, 2.0], [1.0, 1.0]]), np.array([1.0, 1.0]),
                                np.diag([4.0, 1.0]))
    assert d2 == pytest.approx([2.0, 0.0])  # (2^2 / 4 + 1^2 / 1), 0
    x = np.random.default_rng(0).standard_normal((7, 5)) @ np.diag([3.0, 2.0, 0.3, 0.2, 0.1])
    x -= x.mean(axis=0)
    cov = outlier.ppca_covariance(x, explained=0.9)
    eig, vec = np.linalg.eigh(x.T @ x / 6)
    eig, vec = eig[::-1], vec[:, ::-1]
    q = int(np.searchsorted(np.cumsum(eig) / eig.sum(), 0.9) + 1)
    assert q == 2  # the two large directions carry 90% of the variance
    s2 = eig[q:].mean()
    np.testing.assert_allclose(np.linalg.eigvalsh(cov)[::-1], [*eig[:q], *[s2] * 3], rtol=1e-9)
    np.testing.assert_allclose(cov @ vec[:, :q], vec[:, :q] * eig[:q], atol=1e-9)


@pytest.mark.parametrize("seed", [4, 6, 8])
def test_a_demo_with_correlated_action_noise_scores_worst_on_the_outlier_score(seed):
    n = 12
    demos = _demos(n, seed=seed) + _demos(n, seed=seed + 1)
    tasks = ["a"] * n + ["b"] * n
    rng = np.random.default_rng(seed)
    k = n + 5
    noise = np.zeros_like(demos[k])  # AR(1), c = 0.9, 0.02 rad: a noisy leader arm
    for t in range(1, len(noise)):
        noise[t] = 0.9 * noise[t - 1] + np.sqrt(1 - 0.81) * 0.02 * rng.standard_normal(14)
    clean = outlier.outlier_scores(demos, tasks)
    demos[k] = demos[k] + noise
    scores = outlier.outlier_scores(demos, tasks)
    assert int(np.argmin(scores)) == k
    assert scores[k] < clean.min()  # beyond every clean demo's score


@pytest.mark.parametrize("hessian", [
    HessianConfig(method="dense", damping_scale=1e-2, dtype="float64"),
    HessianConfig(method="rta", rank=4, oversampling=0, complement=True, damping_scale=1e-2,
                  dtype="float64"),  # r = P with the complement: exact
])
def test_self_influence_equals_the_dense_computation(tmp_path, hessian):
    rng = np.random.default_rng(0)
    d = 4
    torch.manual_seed(0)  # the known answer below must not depend on the tests run before
    model = torch.nn.Linear(d, 2).double()
    demos = {}
    for i in range(6):
        n = 5 + i
        x = rng.standard_normal((n, d))
        y = rng.standard_normal(n) * (10.0 if i == 3 else 0.3)  # demo 3: labels it cannot fit
        demos[f"demo-{i}"] = [Point(f"demo-{i}:{t}", torch.from_numpy(x[t]), torch.tensor(y[t]))
                              for t in range(n)]
    proj = ProjectionConfig(k_in=2, k_out=2, seed=1)  # one Linear layer: P = 4
    cfg = InfluenceConfig(projection=proj,
                          featurize=FeaturizeConfig(num_draws=1, batch_size=4, dtype="float64"),
                          store=StoreConfig(root=str(tmp_path)), hessian=hessian)
    adapter = SquaredLossAdapter(model)
    result = compute_self_influence(adapter, demos, cfg, checkpoint="ridge")
    # reference: explicit per-sample gradients, projected by the dense Omega (Eq. 4)
    layers = KroneckerFeaturizer(model, proj).layers
    rows = {e: dense_features(adapter, layers, pts, "training_loss", 1, 0).numpy()
            for e, pts in demos.items()}
    g = np.concatenate(list(rows.values()))
    gram = g.T @ g
    lam = 1e-2 * np.trace(gram) / g.shape[1]
    inv = np.linalg.inv(gram + lam * np.eye(g.shape[1]))
    expected = [r.mean(axis=0) @ inv @ r.mean(axis=0) for r in rows.values()]
    assert result.demo_ids == list(demos)
    np.testing.assert_allclose(result.values, expected, rtol=1e-6)
    np.testing.assert_array_equal(result.lengths, [len(p) for p in demos.values()])
    assert int(np.argmax(result.values)) == 3
    again = compute_self_influence(adapter, demos, cfg, checkpoint="ridge")
    assert again.featurized == 0  # the store's features are reused
    np.testing.assert_allclose(again.values, result.values, rtol=1e-12)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """Demos recorded in simulation (no rollouts) and a tiny policy trained on them."""
    from athena_ros.cli import main

    root = tmp_path_factory.mktemp("scorers")
    bags, ckpt = root / "bags", root / "policy"
    assert main(["record-sim", "--tasks", "lift_right", "lift_left", "--episodes", "4",
                 "--out", str(bags), "--seed", "3"]) == 0
    assert main(["train", "--bags", str(bags), "--out", str(ckpt), "--preset", "tiny",
                 "--steps", "20", "--no-progress"]) == 0
    return bags, ckpt


def test_curate_runs_the_offline_scorers_and_self_influence(recorded, tmp_path):
    import json

    from athena_ros.cli import main
    from athena_ros.episodes.reader import load_episodes

    bags, ckpt = recorded
    demos = sorted(load_episodes(bags)[0], key=lambda e: e.episode_id)
    actions, tasks = [d.actions for d in demos], [d.task for d in demos]
    expected = {"jerk": smoothness.jerk_scores(actions, tasks),
                "sparc": smoothness.sparc_scores(actions, tasks),
                "outlier": outlier.outlier_scores(actions, tasks)}
    for method in (*expected, "self_influence"):
        out = tmp_path / f"{method}.json"
        args = ["curate", "--bags", str(bags), "--method", method, "--ratio", "0.25",
                "--out", str(out)]
        if method == "self_influence":
            args += ["--checkpoint", str(ckpt)]
        assert main(args) == 0, method
        result = json.loads(out.read_text())
        by_id = {d["episode_id"]: d["score"] for d in result["demos"]}
        assert result["rollouts_used"] == 0 and len(by_id) == len(demos)
        if method in expected:
            np.testing.assert_allclose([by_id[d.episode_id] for d in demos], expected[method])
        else:
            assert len(set(by_id.values())) == len(demos) and max(by_id.values()) < 0
            assert result["checkpoint_id"] and result["featurized"] == len(demos)
    assert main(["curate", "--bags", str(bags), "--method", "self_influence"]) == 1  # no ckpt
