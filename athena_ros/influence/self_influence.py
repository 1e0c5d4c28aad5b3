"""Self-influence of each demo (TracIn / Kronfluence style): how much a demo's own training
loss depends on the demo, with no rollout needed.

With the engine's per-sample training-loss features (Eq. 5) and its damped inverse ``M`` of
Eq. 3 (``(G^T G + lambda I)^-1``) or Eq. 6 (the rank-r truncation),

    SI_i = phibar_i^T M phibar_i,   phibar_i = Phi_i / H_i = (1 / H_i) sum_{z in xi_i} phi_z,

the influence of upweighting the demo's mean sample on its own mean loss. Dividing the
summed feature by the length keeps long demos from scoring high for their length alone.
Demos the model cannot fit (wrong or noisy labels) have large, idiosyncratic gradients and
score high: they are removed first. The features come from the same feature store as the
influence methods (the training-loss objective, keyed by checkpoint and content), so after an
ATHENA curation only the Hessian stage is recomputed.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from .adapter import InfluenceAdapter
from .config import InfluenceConfig
from .distributed import compute_device, resolve_device
from .featurize import KroneckerFeaturizer, featurize_episodes
from .pipeline import checked
from .rta import RTA, DenseInverse, fit_hessian
from .store import FeatureStore, checkpoint_hash

logger = logging.getLogger(__name__)


def quadratic_diagonal(hessian: RTA | DenseInverse, phi: np.ndarray) -> np.ndarray:
    """``diag(phi M phi^T)`` for rows ``phi`` (n x P) without forming the n x n matrix:
    ``hessian.score(phi, phi)``'s diagonal."""
    phi = np.asarray(phi, dtype=np.float64)
    if not np.isfinite(phi).all():
        raise FloatingPointError("non-finite (NaN/Inf) values in the demo features")
    if isinstance(hessian, DenseInverse):
        return np.einsum("ij,ji->i", phi, scipy.linalg.cho_solve(hessian.factor, phi.T))
    t = phi @ hessian.v
    out = np.sum(t**2 / (hessian.singular_values**2 + hessian.damping), axis=1)
    if hessian.complement:  # the exact inverse 1/lambda on the complement of span(V_r)
        out += (np.sum(phi**2, axis=1) - np.sum(t**2, axis=1)) / hessian.damping
    return out


@dataclass
class SelfInfluenceResult:
    demo_ids: list[str]
    values: np.ndarray  # (n,) SI_i, higher = more self-influential
    lengths: np.ndarray  # (n,) H_i, rows of each demo in G
    skipped: dict[str, str] = field(default_factory=dict)  # episode id -> why left out
    featurized: int = 0  # demos featurized by this call (the others came from the store)
    seconds: dict[str, float] = field(default_factory=dict)
    coverage: dict = field(default_factory=dict)  # influence.coverage.coverage_report


def compute_self_influence(
    adapter: InfluenceAdapter, demos: Mapping[str, object], cfg: InfluenceConfig,
    checkpoint: str | None = None,
) -> SelfInfluenceResult:
    """``SI_i`` of every demo that can be featurized (one process). ``checkpoint`` keys the
    feature store as in ``pipeline.compute_influence``; ``ValueError`` when no demo is left."""
    device = resolve_device(cfg.runtime.device)
    adapter.model.to(device)
    featurizer = KroneckerFeaturizer(adapter.model, cfg.projection)
    checked(featurizer, adapter, demos, cfg)
    versions = {str(k): v.content_digest for k, v in demos.items()
                if hasattr(v, "content_digest")}
    store = FeatureStore(cfg.store.root, checkpoint or checkpoint_hash(adapter.model),
                         "training_loss", cfg.projection, cfg.featurize,
                         featurizer.feature_dim, versions, cfg.store)
    t0 = time.perf_counter()
    skipped: dict[str, str] = {}
    done: list[str] = []
    ids = featurize_episodes(adapter, demos, "training_loss", store, featurizer, cfg.featurize,
                             skipped=skipped, featurized=done)
    if not ids:
        raise ValueError(f"no demo could be featurized: {list(skipped.values())[:3]}")
    t1 = time.perf_counter()
    hessian = fit_hessian(lambda: store.iter_blocks(ids, cfg.store.block_rows), cfg.hessian,
                          dim=featurizer.feature_dim, device=compute_device(device))
    lengths = np.array([store.rows(e).shape[0] for e in ids], dtype=np.float64)
    values = quadratic_diagonal(hessian, store.summed(ids) / lengths[:, None])
    logger.info("self-influence of %d demos (%d featurized)", len(ids), len(done))
    return SelfInfluenceResult(ids, values, lengths, skipped, len(done),
                               {"featurize": t1 - t0, "hessian": time.perf_counter() - t1},
                               featurizer.report)
