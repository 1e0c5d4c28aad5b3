"""Episode-level influence ``S[j, i]`` and performance influence (Eq. 2).

The RTA/dense score is bilinear in (phi_te, phi_tr), so the sum over timestep pairs of
rollout j and demo i collapses onto per-episode summed features::

    S[j, i] = sum_{z^ in tau_j} sum_{z in xi_i} psi(z^, z) = Phi_j^T M Phi_i,

with ``M`` the damped inverse of Eq. 3 or its rank-r truncation of Eq. 6, costing
O((m + n) P r) instead of O(N_te N_tr). Sign convention as Eq. 3/6 (no minus sign); the
pipeline applies the minus of Eq. app_action_inf_sf for the square-flow test quantity.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from .rta import RTA, DenseInverse
from .store import FeatureStore


def episode_scores(
    hessian: RTA | DenseInverse, phi_rollouts: np.ndarray, phi_demos: np.ndarray,
    device: torch.device | None = None,
) -> np.ndarray:
    """(m, n) ``S[j, i]`` from summed rollout (test quantity) and demo (training loss) features,
    computed on ``device`` when given."""
    for name, a in (("rollout", phi_rollouts), ("demo", phi_demos)):
        if not np.isfinite(a).all():
            raise FloatingPointError(f"non-finite (NaN/Inf) values in the {name} features")
    return hessian.score(phi_rollouts, phi_demos, device)


def episode_scores_from_stores(
    hessian: RTA | DenseInverse,
    rollout_store: FeatureStore,
    rollout_ids: Sequence[str],
    demo_store: FeatureStore,
    demo_ids: Sequence[str],
) -> np.ndarray:
    """``episode_scores`` over the summed features held in two feature stores."""
    return episode_scores(hessian, rollout_store.summed(rollout_ids), demo_store.summed(demo_ids))


def check_returns(returns: np.ndarray) -> np.ndarray:
    """Rollout returns R(tau_j) as float array; each must be +1 (success) or -1 (failure)."""
    r = np.asarray(returns, dtype=np.float64)
    if r.ndim != 1 or not np.isin(r, (-1.0, 1.0)).all():
        raise ValueError(f"rollout returns must be a 1-D array of +1/-1, got {returns!r}")
    return r


def check_lengths(lengths: np.ndarray, n: int) -> np.ndarray:
    h = np.asarray(lengths, dtype=np.float64)
    if h.shape != (n,) or (h <= 0).any():
        raise ValueError(f"demo lengths H_i must be {n} positive numbers, got {lengths!r}")
    return h


WEIGHTINGS = ("paper", "balanced", "success")


def return_weights(
    returns: np.ndarray, weighting: str = "paper", mask: np.ndarray | None = None,
    mean: bool = True,
) -> np.ndarray:
    """Weights w_j of the rollouts in ``mask`` (others 0) so that a demo's influence is
    ``sum_j w_j S[j, i] / H_i``.

    * ``paper`` (Eq. 2): ``w_j = R_j / m`` over the m rollouts in ``mask`` (``R_j`` itself
      when ``mean`` is False: Alg. 1's local / cross sums).
    * ``balanced``: successes and failures each averaged, then differenced,
      ``w_j = +1/m_+`` for a success and ``-1/m_-`` for a failure; a class with no rollout in
      ``mask`` contributes nothing. With few successes Eq. 2 is nearly "minus the mean
      influence on failures"; this keeps the successes' half of the signal.
    * ``success``: ``R = 1`` for a success and ``0`` for a failure (the success indicator as
      the return), averaged over the successes in ``mask``: a demo's influence on the policy's
      successful behavior alone. Up to a positive factor the same expectation as the paper's
      form under on-policy rollouts (they differ by a baseline, ``E[grad log pi] = 0``), but a
      demo that lowers the likelihood of every rollout is not rewarded for pushing away from
      the failures. No success in ``mask``: all weights 0.
    """
    r = check_returns(returns)
    keep = np.ones(r.shape, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
    if weighting == "paper":
        return np.where(keep, r, 0.0) / (max(int(keep.sum()), 1) if mean else 1)
    if weighting == "balanced":
        succ, fail = keep & (r > 0), keep & (r < 0)
        return (succ / max(int(succ.sum()), 1)) - (fail / max(int(fail.sum()), 1))
    if weighting == "success":
        succ = keep & (r > 0)
        return succ / max(int(succ.sum()), 1)
    raise ValueError(f"unknown return weighting {weighting!r}; expected one of {WEIGHTINGS}")


def performance_influence(
    s: np.ndarray, returns: np.ndarray, lengths: np.ndarray, weighting: str = "paper"
) -> np.ndarray:
    """Eq. 2: ``(1/m) sum_j R(tau_j) S[j, i] / H_i`` for every demo i; s is (m, n).

    ``weighting='balanced'`` replaces ``R_j / m`` by :func:`return_weights`' class means.
    """
    r = check_returns(returns)
    if s.ndim != 2 or s.shape[0] != r.shape[0] or s.shape[0] == 0:
        raise ValueError(f"S has shape {s.shape}; expected ({r.shape[0]} rollouts, n demos)")
    h = check_lengths(lengths, s.shape[1])
    return (return_weights(r, weighting) @ s) / h
