"""Per-timestep contributions to each demo's local and cross influence (Eq. 2, Alg. 1 l. 4-5).

Eq. 2's episode score is bilinear in summed features (:mod:`.score`),
``S[j, i] = Phi_j^T M Phi_i`` with ``Phi_i = sum_{z in xi_i} phi_z``, so a return-weighted sum
over rollouts splits over the demo's samples before the sum is taken::

    Psi(i) = (1/H_i) sum_j w_j S[j, i] = sum_{z in xi_i} (M u)^T phi_z / H_i,
    u = sum_j w_j Phi_j  (= Phi_te^T w).

With Alg. 1's weights (:func:`.score.return_weights` over the own task's rollouts for the
local term, over the other tasks' for the cross term, ``mean=False`` as
:func:`.mii.split_influence`) there is one ``u`` per task and term, so the contributions of
every sample cost one product ``M u`` per task and term plus one matrix-vector product over
the demo rows the feature store already holds: no second featurization, no second pass of the
Hessian stage. The contributions of a demo sum to its ``DemoScores.local`` / ``.cross``
exactly (up to float rounding), and through Eq. 2 to ``S``.

The pipeline's ``sign`` (the minus of Eq. app_action_inf_sf for the square-flow test quantity)
multiplies the contributions as it multiplies ``S``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .distributed import LOCAL, Reducer
from .rta import RTA, DenseInverse
from .score import return_weights


@dataclass
class Timesteps:
    """Every scored demo's per-timestep contributions to its local and cross influence.

    Demo ``ids[k]``'s frame ``t`` contributes ``local[offsets[k] + t]`` to its local influence
    (Alg. 1 line 4, already divided by H_i), so that the contributions of a demo sum to
    ``DemoScores.local`` (and ``cross`` to ``DemoScores.cross``; zeros with one task). Written
    beside the result as ``curation_<method>_timesteps.npz`` (:meth:`save`); re-exported by
    :mod:`athena_ros.curation.stretches`, whose readers use it there."""

    ids: list[str]
    offsets: np.ndarray  # (n + 1,) int64
    local: np.ndarray  # (offsets[-1],) float64
    cross: np.ndarray  # (offsets[-1],) float64

    def of(self, episode_id: str) -> tuple[np.ndarray, np.ndarray]:
        """(local, cross) per-timestep contributions of one demo."""
        k = self.ids.index(episode_id)
        a, b = int(self.offsets[k]), int(self.offsets[k + 1])
        return self.local[a:b], self.cross[a:b]

    def save(self, path: Any) -> None:
        np.savez(path, ids=np.asarray(self.ids, dtype=str), offsets=self.offsets,
                 local=self.local, cross=self.cross)

    @classmethod
    def load(cls, path: Any) -> Timesteps:
        with np.load(path, allow_pickle=False) as z:
            out = cls([str(i) for i in z["ids"]], z["offsets"].astype(np.int64),
                      z["local"].astype(np.float64), z["cross"].astype(np.float64))
        n = len(out.ids)
        if out.offsets.shape != (n + 1,) or out.local.shape != (int(out.offsets[-1]),) \
                or out.cross.shape != out.local.shape:
            raise ValueError(f"{path}: inconsistent per-timestep contributions")
        return out


def frame_rows(sample_ids: Sequence[str], episode_id: str) -> np.ndarray:
    """Row of each frame: ``order[t]`` is the row of sample ``f"{episode_id}:{t}"`` when the
    ids are exactly those of frames 0..H-1 (our adapter's form, any order); else the rows in
    stored order (a plug-in's own ids: its samples are taken as its frames, in order)."""
    n = len(sample_ids)
    prefix = f"{episode_id}:"
    frames = []
    for sid in sample_ids:
        tail = sid[len(prefix):] if sid.startswith(prefix) else ""
        if not tail.isdigit():
            return np.arange(n)
        frames.append(int(tail))
    if sorted(frames) != list(range(n)):
        return np.arange(n)
    return np.argsort(np.asarray(frames, dtype=np.int64), kind="stable")


def timestep_contributions(
    hessian: RTA | DenseInverse,
    phi_te: np.ndarray,
    store: Any,
    demo_ids: Sequence[str],
    lengths: np.ndarray,
    returns: np.ndarray,
    demo_tasks: Sequence[str],
    rollout_tasks: Sequence[str],
    weighting: str,
    sign: float,
    own: Sequence[str] | None = None,
    reducer: Reducer = LOCAL,
) -> Timesteps:
    """:class:`Timesteps` of ``demo_ids`` (in order) from the rollouts' summed features
    ``phi_te`` (m, P) and the demos' rows in ``store`` (a ``FeatureStore``), weighted as
    :func:`.mii.split_influence` with ``weighting`` (already resolved, e.g. ``success``'s
    fallback to ``paper``) and multiplied by the pipeline's ``sign``.

    With several ranks each computes the demos of ``own`` (its shard) and the rest are zeros
    before the all-reduce, so every rank returns the whole, exact result."""
    dt = np.asarray(demo_tasks, dtype=object)
    rt = np.asarray(rollout_tasks, dtype=object)
    tasks = sorted(set(dt.tolist()))
    # one u per task and term (Alg. 1's local and cross sums), then v = M u for all at once
    u = np.stack([return_weights(returns, weighting, mask, mean=False) @ phi_te
                  for task in tasks for mask in (rt == task, rt != task)])
    v = apply_inverse(hessian, u)
    lengths = np.asarray(lengths, dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    out = np.zeros((2, int(offsets[-1])))
    mine = set(demo_ids if own is None else own)
    for k, eid in enumerate(demo_ids):
        if eid not in mine:
            continue
        c = tasks.index(dt[k])
        rows = np.asarray(store.rows(eid), dtype=np.float64)
        if rows.shape[0] != lengths[k]:
            raise ValueError(f"demo {eid}: {rows.shape[0]} feature rows, H_i = {lengths[k]}")
        per_row = sign * (rows @ v[2 * c:2 * c + 2].T) / lengths[k]  # (H_i, 2): local, cross
        order = frame_rows(store.sample_ids(eid), eid)
        out[:, offsets[k]:offsets[k + 1]] = per_row[order].T
    out = reducer.sum(out)
    return Timesteps(list(demo_ids), offsets, out[0].copy(), out[1].copy())


def apply_inverse(hessian: RTA | DenseInverse, u: np.ndarray) -> np.ndarray:
    """(k, P) ``M u`` for the rows of ``u`` with the Hessian stage's ``M`` (symmetric):
    Eq. 3's ``(G^T G + lambda I)^-1`` or Eq. 6's ``V_r (S_r^2 + lambda I)^-1 V_r^T`` plus, with
    the complement, ``(I - V_r V_r^T) / lambda``; the same ``M`` as ``hessian.score`` uses."""
    u = np.asarray(u, dtype=np.float64)
    if isinstance(hessian, DenseInverse):
        import scipy.linalg

        return scipy.linalg.cho_solve(hessian.factor, u.T).T
    vr = np.asarray(hessian.v, dtype=np.float64)
    sv = np.asarray(hessian.singular_values, dtype=np.float64)
    t = u @ vr
    out = (t / (sv**2 + hessian.damping)) @ vr.T
    if hessian.complement:
        out += (u - t @ vr.T) / hessian.damping
    return out
