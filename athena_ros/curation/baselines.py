"""Baselines of App. B.3 on plain per-demo action arrays (T_i x 14, ALOHA layout).

Each returns one score per demo, higher = kept first, for ``select.select``.
Action layout: arm-motion dims 0-5 and 7-12, left gripper 6, right gripper 13.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

ARM_DIMS = (0, 1, 2, 3, 4, 5, 7, 8, 9, 10, 11, 12)
GRIPPER_DIMS = (6, 13)


def check_actions(
    actions: Sequence[np.ndarray], min_len: int = 1, width: int | None = 14
) -> list[np.ndarray]:
    """The demos' actions as float64 (T_i >= ``min_len``, ``width``) arrays (``width`` None:
    any, the same for all); a bad shape or a non-finite value is refused, naming the demo."""
    out: list[np.ndarray] = []
    for i, a in enumerate(actions):
        a = np.asarray(a, dtype=np.float64)
        want = width if width is not None else (out[0].shape[1] if out else None)
        if a.ndim != 2 or a.shape[0] < min_len or (want is not None and a.shape[1] != want):
            raise ValueError(f"demo {i}: actions of shape {a.shape}; expected (T>={min_len}, "
                             f"{want if want is not None else 'd'})")
        if not np.isfinite(a).all():
            raise FloatingPointError(f"demo {i}: non-finite action values")
        out.append(a)
    return out


def random_scores(n: int, seed: int) -> np.ndarray:
    """Random: uniform scores from a seeded generator."""
    return np.random.default_rng(seed).random(n)


def oracle_scores(actions: Sequence[np.ndarray]) -> np.ndarray:
    """Oracle: ``S = -T(xi_i)``, shorter demos first."""
    return -np.array([a.shape[0] for a in check_actions(actions)], dtype=np.float64)


def _cosine_distance(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Row-wise ``1 - cos(u, v)``; 0 when both rows are zero, 1 when exactly one is."""
    nu, nv = np.linalg.norm(u, axis=1), np.linalg.norm(v, axis=1)
    dot = (u * v).sum(axis=1)
    both = (nu == 0) & (nv == 0)
    denom = np.where((nu == 0) | (nv == 0), 1.0, nu * nv)
    cos = np.clip(np.where((nu == 0) | (nv == 0), 0.0, dot / denom), -1.0, 1.0)
    return np.where(both, 0.0, 1.0 - cos)


def tss_frame_scores(actions: np.ndarray, gamma: float = 1.0) -> np.ndarray:
    """Frame scores for t >= 1 (App. B.3).

    ``S(t) = D_cos(m_t, m_{t-1}) + gamma (|g^L_t - g^L_{t-1}| + |g^R_t - g^R_{t-1}|)``.
    """
    a = check_actions([actions], min_len=2)[0]
    m = a[:, ARM_DIMS]
    g = a[:, GRIPPER_DIMS]
    return _cosine_distance(m[1:], m[:-1]) + gamma * np.abs(np.diff(g, axis=0)).sum(axis=1)


def tss_scores(
    actions: Sequence[np.ndarray], gamma: float = 1.0, aggregate: str = "mean"
) -> np.ndarray:
    """TSS: frame scores aggregated per demo ('mean' or 'sum'); larger changes first."""
    if aggregate not in ("mean", "sum"):
        raise ValueError(f"TSS aggregate must be 'mean' or 'sum', got {aggregate!r}")
    agg = np.mean if aggregate == "mean" else np.sum
    return np.array([agg(tss_frame_scores(a, gamma)) for a in actions])


def resample(actions: np.ndarray, length: int) -> np.ndarray:
    """Linear interpolation of a (T, d) trajectory onto ``length`` evenly spaced times."""
    a = np.asarray(actions, dtype=np.float64)
    if a.shape[0] == 1:
        return np.repeat(a, length, axis=0)
    src = np.linspace(0.0, 1.0, a.shape[0])
    dst = np.linspace(0.0, 1.0, length)
    return np.stack([np.interp(dst, src, a[:, k]) for k in range(a.shape[1])], axis=1)


def distillation_scores(
    actions: Sequence[np.ndarray], tasks: Sequence[str], length: int = 100
) -> np.ndarray:
    """Distillation: ``||Resample(xi_i) - mu_task(i)||_F``, mu the task's mean resampled demo."""
    acts = check_actions(actions)
    if len(tasks) != len(acts):
        raise ValueError(f"{len(acts)} demos but {len(tasks)} task labels")
    res = np.stack([resample(a, length) for a in acts])
    t = np.asarray(tasks, dtype=object)
    out = np.empty(len(acts))
    for task in set(t):
        idx = np.flatnonzero(t == task)
        mu = res[idx].mean(axis=0)
        out[idx] = np.linalg.norm((res[idx] - mu).reshape(len(idx), -1), axis=1)
    return out
