"""Multivariate outlier score of each demo's actions: the offline scorer that catches
correlated action noise.

Each demo is summarized by per-dimension statistics of its action labels (T x d):
``f_i = [mean_t a_t, std_t a_t, rms_t (a_{t+1} - a_t)]`` (3d numbers). Within each task the
features are standardized robustly (median, 1.4826 MAD) and a robust location and scatter are
fit by concentration steps (the C-steps of FAST-MCD, Rousseeuw & Van Driessen 1999): the
``support`` fraction of demos closest to the current fit is refit until the subset is stable.
The scatter is the probabilistic-PCA covariance of the subset (Tipping & Bishop 1999): its
leading principal directions as they are, the others at the mean variance of the sample's
other directions, so it stays invertible with fewer demos than features, and a demo that
leaves the subspace the demos vary in is far. A demo's score is its squared Mahalanobis
distance

    d_i^2 = (z_i - mu)^T Sigma^-1 (z_i - mu),

divided by the task's median ``d^2`` (so tasks compare) and negated for ``select.select``:
the most outlying demos are removed first.

What it sees: correlated action noise (a noisy leader arm), an idle arm that moves, a gripper
that opens when it should hold, another IK branch. What it does not: a constant label offset
of a few centiradians on the moving arm is within the spread that the cube's pose gives the
per-demo means of simulated clean demos, and a demo that is plausible but wrong (the
``blind`` defect) is not an outlier at all.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from athena_ros.curation.baselines import check_actions

SUPPORT = 0.75  # fraction of each task's demos the robust fit is made on
EXPLAINED = 0.9  # variance share of the principal directions the scatter keeps
C_STEPS = 20  # concentration steps at most (they converge in a few)


def demo_features(actions: np.ndarray) -> np.ndarray:
    """``[mean, std, rms step difference]`` of each action dimension: (3 d,)."""
    a = np.asarray(actions, dtype=np.float64)
    steps = np.diff(a, axis=0) if len(a) > 1 else np.zeros_like(a)
    return np.concatenate([a.mean(axis=0), a.std(axis=0), np.sqrt(np.mean(steps**2, axis=0))])


def ppca_covariance(x: np.ndarray, explained: float = EXPLAINED) -> np.ndarray:
    """Probabilistic-PCA covariance of centred rows ``x`` (n x k), Tipping & Bishop 1999:
    ``V_q (L_q - s2 I) V_q^T + s2 I``, the ``q`` leading components (those explaining
    ``explained`` of the variance, at most n - 2) kept and the other directions given the
    mean variance ``s2`` of the sample's remaining ``rank - q`` directions; invertible with
    fewer rows than features."""
    n, k = x.shape
    _, sv, vt = np.linalg.svd(x, full_matrices=True)
    eig = np.zeros(k)
    eig[: len(sv)] = sv**2 / max(n - 1, 1)
    total = float(eig.sum())
    share = np.cumsum(eig) / total if total > 0 else np.ones(k)
    q = int(min(max(1, np.searchsorted(share, explained) + 1), max(1, n - 2), k - 1))
    rank = min(n - 1, k)  # the sample varies in at most n - 1 directions
    s2 = max(float(eig[q:rank].sum()) / max(rank - q, 1), 1e-9 * total / k, 1e-300)
    v = vt[:q].T
    return v @ np.diag(eig[:q] - s2) @ v.T + s2 * np.eye(k)


def mahalanobis_sq(z: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """``(z_i - mean)^T cov^-1 (z_i - mean)`` for every row ``z_i``."""
    diff = np.atleast_2d(z) - mean
    return np.einsum("ij,ij->i", diff, np.linalg.solve(cov, diff.T).T)


def robust_standardize(f: np.ndarray) -> np.ndarray:
    """``(f - median) / max(1.4826 MAD, 0.1 std)`` per column (1 for a constant column): the
    floor keeps a feature that the typical demos do not vary in (a scripted gripper command)
    from dominating by a division by almost 0."""
    med = np.median(f, axis=0)
    scale = np.maximum(1.4826 * np.median(np.abs(f - med), axis=0), 0.1 * f.std(axis=0))
    return (f - med) / np.where(scale > 1e-12, scale, 1.0)


def robust_distances(f: np.ndarray, support: float = SUPPORT) -> np.ndarray:
    """Squared robust Mahalanobis distance of each row of ``f`` (n x k) to the C-step fit on
    ``ceil(support n)`` rows (at least 2); all 0 for fewer than 3 rows."""
    n = len(f)
    if n < 3:
        return np.zeros(n)
    z = robust_standardize(f)
    h = min(n, max(2, math.ceil(support * n)))
    subset = np.sort(np.argsort(np.sum(z**2, axis=1), kind="stable")[:h])
    for _ in range(C_STEPS):
        mean = z[subset].mean(axis=0)
        cov = ppca_covariance(z[subset] - mean)
        d = mahalanobis_sq(z, mean, cov)
        new = np.sort(np.argsort(d, kind="stable")[:h])
        if np.array_equal(new, subset):
            break
        subset = new
    return d


def outlier_scores(actions: Sequence[np.ndarray], tasks: Sequence[str],
                   support: float = SUPPORT) -> np.ndarray:
    """``-d_i^2 / median_task d^2``: each task's most outlying demos removed first."""
    acts = check_actions(actions, min_len=1, width=None)
    if len(tasks) != len(acts):
        raise ValueError(f"{len(acts)} demos but {len(tasks)} task labels")
    feats = np.stack([demo_features(a) for a in acts])
    t = np.asarray(tasks, dtype=object)
    out = np.empty(len(acts))
    for task in sorted(set(tasks)):
        idx = np.flatnonzero(t == task)
        d = robust_distances(feats[idx], support)
        med = float(np.median(d))
        out[idx] = -(d / med if med > 0 else d)
    return out
