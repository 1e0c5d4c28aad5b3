"""Inverse-Hessian stage: Random Truncated Approximation (Eq. 6) and the dense reference (Eq. 3).

Both see ``G`` (N x P, rows ``phi_z``) only as a stream of row blocks, so memory is
O(P^2) for the dense reference and O(P (r + p)) for RTA, never O(N P).

* Dense (Eq. 3): ``psi = phi_te^T (G^T G + lambda I)^-1 phi_tr``, Cholesky of the accumulated
  Gram matrix; O(N P^2 + P^3).
* RTA (Eq. 6): ``G ~ U_r S_r V_r^T`` by a randomized range finder (Halko et al. 2011) with
  oversampling p and q power iterations, run on ``G^T G = V S^2 V^T`` as a streamed subspace
  iteration (each pass accumulates ``G_b^T (G_b Q)``), finished by a stabilized Nystrom step
  (Tropp et al. 2017) that reads ``V_r`` and ``S_r^2`` off the last product without another
  pass; q + 1 passes, O(N P (r + p)) each. Scores ``phi~_te^T (S_r^2 + lambda I)^-1 phi~_tr``
  with ``phi~ = V_r^T phi``. Optionally the exact inverse on the complement of span(V_r) is
  added, ``(1/lambda)(phi_te.phi_tr - phi~_te.phi~_tr)``, which makes the result exact when
  G has rank <= r. It replaces ``(s_i^2 + lambda)^-1`` by ``1/lambda`` on the discarded
  directions, so it helps once r reaches the eigenvalues below lambda; with r too small it
  overweights the tail (then the plain truncation is closer).

Damping rule (both methods, unless ``HessianConfig.damping`` is set):
``lambda = damping_scale * trace(G^T G) / P``, a fixed fraction (default 0.1) of the mean
eigenvalue of ``G^T G``, so it scales with the features and with N.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from .config import HessianConfig

logger = logging.getLogger(__name__)

BlockSource = Callable[[], Iterable[np.ndarray]]
"""A callable returning a fresh iterator over the row blocks of G (called once per pass)."""


def array_blocks(g: np.ndarray, block_rows: int) -> BlockSource:
    """A ``BlockSource`` over an in-memory or memory-mapped array."""

    def blocks() -> Iterator[np.ndarray]:
        for start in range(0, g.shape[0], block_rows):
            yield g[start : start + block_rows]

    return blocks


def _rows(blocks: BlockSource) -> Iterator[tuple[int, np.ndarray]]:
    """(first row index, block) over a pass; checks the block shape."""
    row = 0
    for block in blocks():
        if block.ndim != 2:
            raise ValueError(f"row block of G has shape {block.shape}; expected (rows, P)")
        yield row, block
        row += block.shape[0]


def _raise_non_finite(block: np.ndarray, row: int) -> None:
    bad = np.argwhere(~np.isfinite(block))
    if len(bad):
        raise FloatingPointError(f"non-finite value (NaN/Inf) in row {row + int(bad[0][0])} of G")


def _sum_squares(block: np.ndarray, row: int) -> float:
    """``||block||_F^2``; a NaN/Inf entry (which makes it non-finite) is located and named."""
    total = float(np.vdot(block, block))
    if not np.isfinite(total):
        _raise_non_finite(block, row)
        total = float(np.sum(np.square(block, dtype=np.float64)))  # float32 overflow only
    return total


def damping_value(trace: float, dim: int, cfg: HessianConfig) -> float:
    """``cfg.damping`` if set, else ``cfg.damping_scale * trace(G^T G) / P``."""
    if cfg.damping is not None:
        if cfg.damping <= 0:
            raise ValueError(f"damping must be positive, got {cfg.damping}")
        return float(cfg.damping)
    if trace <= 0:
        raise ValueError("all features are zero: trace(G^T G) = 0, no damping rule applies")
    return cfg.damping_scale * trace / dim


@dataclass
class DenseInverse:
    """Eq. 3: Cholesky factor of ``G^T G + lambda I``."""

    factor: tuple[np.ndarray, bool]
    damping: float
    n_rows: int

    def score(self, phi_te: np.ndarray, phi_tr: np.ndarray) -> np.ndarray:
        """(m, n) ``phi_te^T (G^T G + lambda I)^-1 phi_tr``."""
        x = scipy.linalg.cho_solve(self.factor, np.asarray(phi_tr, dtype=np.float64).T)
        return np.asarray(phi_te, dtype=np.float64) @ x


@dataclass
class RTA:
    """Eq. 6: ``V_r`` (P x r), ``S_r`` (r,) of G, damping and the complement option."""

    v: np.ndarray
    singular_values: np.ndarray
    damping: float
    complement: bool
    n_rows: int

    def score(self, phi_te: np.ndarray, phi_tr: np.ndarray) -> np.ndarray:
        """(m, n) ``phi~_te^T (S_r^2 + lambda I)^-1 phi~_tr`` (+ the complement term)."""
        phi_te = np.asarray(phi_te, dtype=np.float64)
        phi_tr = np.asarray(phi_tr, dtype=np.float64)
        t_te, t_tr = phi_te @ self.v, phi_tr @ self.v
        s = (t_te / (self.singular_values**2 + self.damping)) @ t_tr.T
        if self.complement:
            s += (phi_te @ phi_tr.T - t_te @ t_tr.T) / self.damping
        return s


def fit_dense(blocks: BlockSource, cfg: HessianConfig) -> DenseInverse:
    """Accumulate ``G^T G`` over row blocks, add lambda I, Cholesky (Eq. 3)."""
    dtype = np.dtype(cfg.dtype)
    gram: np.ndarray | None = None
    n = 0
    for row, block in _rows(blocks):
        b = block.astype(dtype, copy=False)
        prod = b.T @ b
        if not np.isfinite(np.diagonal(prod)).all():  # diag = column sums of squares
            _raise_non_finite(b, row)
        if gram is None:
            gram = prod.astype(np.float64)
        else:
            gram += prod
        n += b.shape[0]
    if gram is None:
        raise ValueError("G has no rows")
    lam = damping_value(float(np.trace(gram)), gram.shape[0], cfg)
    gram[np.diag_indices_from(gram)] += lam
    logger.info("dense Hessian: N=%d, P=%d, lambda=%.4g", n, gram.shape[0], lam)
    return DenseInverse(scipy.linalg.cho_factor(gram, lower=True), lam, n)


def _gram_times(blocks: BlockSource, q: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """One pass over G: ``G^T G q``, accumulated block by block."""
    out = np.zeros_like(q)
    qd = q.astype(dtype)
    for _, block in _rows(blocks):
        b = block.astype(dtype, copy=False)
        out += b.T @ (b @ qd)
    return out


def _nystrom(y: np.ndarray, q: np.ndarray, dtype: np.dtype) -> tuple[np.ndarray, np.ndarray]:
    """Eigenpairs of ``G^T G ~ Y (Q^T Y)^-1 Y^T`` (Y = G^T G Q), stabilized by a shift nu.

    nu starts at float64 round-off (a shift at the products' float32 round-off distorts the
    eigenvalues near lambda) and grows to the products' round-off only if the core is not
    numerically positive definite.
    """
    for eps in (np.finfo(np.float64).eps, np.finfo(dtype).eps):
        nu = np.sqrt(q.shape[0]) * eps * np.linalg.norm(y)
        y_nu = y + nu * q
        core = q.T @ y_nu
        try:
            chol = np.linalg.cholesky((core + core.T) / 2)
        except np.linalg.LinAlgError:
            continue
        b = scipy.linalg.solve_triangular(chol, y_nu.T, lower=True).T
        u, sv, _ = np.linalg.svd(b, full_matrices=False)
        return u, np.maximum(sv**2 - nu, 0.0)
    raise np.linalg.LinAlgError("Nystrom core of G^T G is not positive definite")


def fit_rta(blocks: BlockSource, cfg: HessianConfig) -> RTA:
    """Randomized truncated SVD of G streamed in row blocks (Eq. 6); q + 1 passes over G.

    The first pass also sums ``trace(G^T G)`` for the damping rule and checks for NaN/Inf.
    """
    dtype = np.dtype(cfg.dtype)
    q = y = qd = None
    trace = 0.0
    n = dim = 0
    for row, block in _rows(blocks):
        if q is None:
            dim = int(block.shape[1])
            if cfg.rank < 1 or cfg.rank > dim:
                raise ValueError(f"rank r={cfg.rank} must be in [1, P={dim}]")
            width = min(cfg.rank + max(cfg.oversampling, 0), dim)
            q, _ = np.linalg.qr(np.random.default_rng(cfg.seed).standard_normal((dim, width)))
            y = np.zeros_like(q)
            qd = q.astype(dtype)
        if block.shape[1] != dim:
            raise ValueError(f"row block of G has {block.shape[1]} columns; expected {dim}")
        b = block.astype(dtype, copy=False)
        trace += _sum_squares(b, row)
        y += b.T @ (b @ qd)
        n += b.shape[0]
    if q is None or y is None:
        raise ValueError("G has no rows")
    if cfg.rank > n:
        raise ValueError(
            f"rank r={cfg.rank} is larger than the data allows: G has N={n} rows (P={dim}), "
            f"so rank(G) <= {min(n, dim)}"
        )
    for _ in range(cfg.power_iters):
        q, _ = np.linalg.qr(y)
        y = _gram_times(blocks, q, dtype)
    u, eig = _nystrom(y, q, dtype)
    eig = eig[: cfg.rank]
    lam = damping_value(trace, dim, cfg)
    captured = float(eig.sum() / trace) if trace > 0 else 0.0
    logger.info(
        "RTA: N=%d, P=%d, r=%d (+%d oversampling), q=%d, lambda=%.4g, "
        "top-r energy %.1f%% of trace(G^T G)",
        n, dim, cfg.rank, q.shape[1] - cfg.rank, cfg.power_iters, lam, 100 * captured,
    )
    return RTA(u[:, : cfg.rank], np.sqrt(eig), lam, cfg.complement, n)


def fit_hessian(blocks: BlockSource, cfg: HessianConfig) -> RTA | DenseInverse:
    """``fit_rta`` or ``fit_dense`` according to ``cfg.method``."""
    if cfg.method == "rta":
        return fit_rta(blocks, cfg)
    if cfg.method == "dense":
        return fit_dense(blocks, cfg)
    raise ValueError(f"unknown Hessian method {cfg.method!r}; expected 'rta' or 'dense'")
