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

Across ranks (``distributed.Reducer``): each rank streams its shard of the rows; the partial
``G_b^T (G_b Q)``, traces, row counts and Gram matrices are summed by the reducer, after which
every rank runs the same small steps (QR, Nystrom, Cholesky) and rank 0's result is broadcast.
With ``device`` (a torch device) the block products run there; the small steps stay on the host.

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
import torch

from .config import HessianConfig
from .distributed import LOCAL, Reducer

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


def _on(a: np.ndarray, device: torch.device | None, dtype: np.dtype):
    """``a`` as ``dtype`` for the products: a numpy array (host) or a tensor on ``device``."""
    if device is None:
        return np.asarray(a).astype(dtype, copy=False)
    t = torch.from_numpy(np.ascontiguousarray(a))
    return t.to(device=device, dtype=getattr(torch, np.dtype(dtype).name), non_blocking=True)


def _host(a) -> np.ndarray:
    return a.cpu().numpy() if isinstance(a, torch.Tensor) else a


def _zeros(shape: tuple[int, ...], device: torch.device | None):
    """A float64 accumulator on the host or on ``device``."""
    if device is None:
        return np.zeros(shape)
    return torch.zeros(shape, dtype=torch.float64, device=device)


def _block_sum_squares(b, block: np.ndarray, row: int) -> float:
    """``_sum_squares`` of the product-dtype block ``b`` (host array or device tensor)."""
    if not isinstance(b, torch.Tensor):
        return _sum_squares(b, row)
    total = float(torch.sum(torch.square(b.to(torch.float64))))  # no float32 overflow
    if not np.isfinite(total):
        _raise_non_finite(block, row)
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

    def score(
        self, phi_te: np.ndarray, phi_tr: np.ndarray, device: torch.device | None = None
    ) -> np.ndarray:
        """(m, n) ``phi_te^T (G^T G + lambda I)^-1 phi_tr`` (the reference solves on the host,
        whatever ``device``)."""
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

    def score(
        self, phi_te: np.ndarray, phi_tr: np.ndarray, device: torch.device | None = None
    ) -> np.ndarray:
        """(m, n) ``phi~_te^T (S_r^2 + lambda I)^-1 phi~_tr`` (+ the complement term), float64,
        computed on ``device`` when given."""
        phi_te, phi_tr, v, sv = (_on(a, device, np.dtype(np.float64))
                                 for a in (phi_te, phi_tr, self.v, self.singular_values))
        t_te, t_tr = phi_te @ v, phi_tr @ v
        s = (t_te / (sv**2 + self.damping)) @ t_tr.T
        if self.complement:
            s += (phi_te @ phi_tr.T - t_te @ t_tr.T) / self.damping
        return _host(s)


def _dim(block_dim: int | None, dim: int | None, reducer: Reducer) -> int | None:
    """P: given, or read off the first block; several ranks need it given (a rank may hold no
    rows)."""
    if dim is None and reducer.world_size > 1:
        raise ValueError("the Hessian stage over several ranks needs the feature dimension P")
    if dim is not None and block_dim is not None and block_dim != dim:
        raise ValueError(f"row block of G has {block_dim} columns; expected {dim}")
    return dim if dim is not None else block_dim


def fit_dense(
    blocks: BlockSource,
    cfg: HessianConfig,
    reducer: Reducer = LOCAL,
    dim: int | None = None,
    device: torch.device | None = None,
) -> DenseInverse:
    """Accumulate ``G^T G`` over row blocks and ranks, add lambda I, Cholesky (Eq. 3)."""
    dtype = np.dtype(cfg.dtype)
    dim = _dim(None, dim, reducer)
    gram = None
    n = 0
    for row, block in _rows(blocks):
        dim = _dim(block.shape[1], dim, reducer)
        b = _on(block, device, dtype)
        prod = b.T @ b
        if not np.isfinite(_host(prod.diagonal())).all():  # diag = column sums of squares
            _raise_non_finite(block, row)
        if gram is None:
            gram = _zeros((dim, dim), device)
        gram += prod
        n += b.shape[0]
    n = int(reducer.sum(np.array([n]))[0])
    if n == 0 or dim is None:
        raise ValueError("G has no rows")
    gram = reducer.broadcast(reducer.sum(np.zeros((dim, dim)) if gram is None else _host(gram)))
    lam = damping_value(float(np.trace(gram)), dim, cfg)
    gram[np.diag_indices_from(gram)] += lam
    logger.info("dense Hessian: N=%d, P=%d, lambda=%.4g", n, dim, lam)
    return DenseInverse(scipy.linalg.cho_factor(gram, lower=True), lam, n)


def _gram_times(
    blocks: BlockSource, q: np.ndarray, dtype: np.dtype, device: torch.device | None = None,
    trace: bool = False,
) -> tuple[np.ndarray, float, int]:
    """One pass over this rank's rows of G: ``G^T G q`` and, with ``trace``, ``||G||_F^2``
    (NaN/Inf located); also the number of rows."""
    out = _zeros(q.shape, device)
    qd = _on(q, device, dtype)
    total, n = 0.0, 0
    for row, block in _rows(blocks):
        if block.shape[1] != q.shape[0]:
            raise ValueError(f"row block of G has {block.shape[1]} columns; expected {q.shape[0]}")
        b = _on(block, device, dtype)
        if trace:
            total += _block_sum_squares(b, block, row)
        out += b.T @ (b @ qd)
        n += b.shape[0]
    return _host(out), total, n


def one_pass(
    blocks: BlockSource, width: int, dim: int, dtype: str = "float32",
    device: torch.device | None = None,
) -> np.ndarray:
    """``G^T (G Q)`` for a random (P, width) Q: the bare streaming pass RTA is built on (the
    floor its time is measured against)."""
    q = np.random.default_rng(0).standard_normal((dim, width))
    return _gram_times(blocks, q, np.dtype(dtype), device)[0]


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


def fit_rta(
    blocks: BlockSource,
    cfg: HessianConfig,
    reducer: Reducer = LOCAL,
    dim: int | None = None,
    device: torch.device | None = None,
) -> RTA:
    """Randomized truncated SVD of G streamed in row blocks (Eq. 6); q + 1 passes over G.

    The first pass also sums ``trace(G^T G)`` for the damping rule and checks for NaN/Inf.
    ``reducer`` sums each pass over the ranks (each streaming its own rows); ``dim`` (P) is
    needed then. ``device``: where the block products run.
    """
    dtype = np.dtype(cfg.dtype)
    if dim is None:  # single process: P from the first block
        first = next(iter(blocks()), None)
        dim = _dim(None if first is None else first.shape[1], None, reducer)
        if dim is None:
            raise ValueError("G has no rows")
    dim = _dim(None, dim, reducer)
    if cfg.rank < 1 or cfg.rank > dim:
        raise ValueError(f"rank r={cfg.rank} must be in [1, P={dim}]")
    width = min(cfg.rank + max(cfg.oversampling, 0), dim)
    q, _ = np.linalg.qr(np.random.default_rng(cfg.seed).standard_normal((dim, width)))
    y, trace, n = _gram_times(blocks, q, dtype, device, trace=True)
    y = reducer.sum(y)
    trace, n = (float(v) for v in reducer.sum(np.array([trace, n])))
    n = int(n)
    if n == 0:
        raise ValueError("G has no rows")
    if cfg.rank > n:
        raise ValueError(
            f"rank r={cfg.rank} is larger than the data allows: G has N={n} rows (P={dim}), "
            f"so rank(G) <= {min(n, dim)}"
        )
    for _ in range(cfg.power_iters):
        q, _ = np.linalg.qr(y)
        y = reducer.sum(_gram_times(blocks, q, dtype, device)[0])
    u, eig = _nystrom(y, q, dtype)
    v = reducer.broadcast(u[:, : cfg.rank])  # every rank holds rank 0's factors
    eig = reducer.broadcast(eig[: cfg.rank])
    lam = damping_value(trace, dim, cfg)
    captured = float(eig.sum() / trace) if trace > 0 else 0.0
    logger.info(
        "RTA: N=%d, P=%d, r=%d (+%d oversampling), q=%d, lambda=%.4g, "
        "top-r energy %.1f%% of trace(G^T G)",
        n, dim, cfg.rank, q.shape[1] - cfg.rank, cfg.power_iters, lam, 100 * captured,
    )
    return RTA(v, np.sqrt(eig), lam, cfg.complement, n)


def fit_hessian(
    blocks: BlockSource,
    cfg: HessianConfig,
    reducer: Reducer = LOCAL,
    dim: int | None = None,
    device: torch.device | None = None,
) -> RTA | DenseInverse:
    """``fit_rta`` or ``fit_dense`` according to ``cfg.method`` (same arguments)."""
    if cfg.method == "rta":
        return fit_rta(blocks, cfg, reducer, dim, device)
    if cfg.method == "dense":
        return fit_dense(blocks, cfg, reducer, dim, device)
    raise ValueError(f"unknown Hessian method {cfg.method!r}; expected 'rta' or 'dense'")
