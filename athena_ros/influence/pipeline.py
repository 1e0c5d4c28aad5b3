"""End to end: demos and labeled rollouts -> features -> Hessian stage -> S[j, i] -> scores.

The one call the curator node and ``athena-ros curate`` need: per-sample Kronecker features
(Eq. 5), the Hessian stage (Eq. 3 dense or Eq. 6 RTA), episode scores ``S[j, i]`` and the
performance influence or MII (Eq. 2, Prop. 4.1).
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np

from .adapter import InfluenceAdapter
from .config import InfluenceConfig
from .distributed import (
    LOCAL,
    Reducer,
    check_index,
    compute_device,
    resolve_device,
    shard,
    summed_features,
)
from .featurize import EpisodeSource, KroneckerFeaturizer, featurize_episodes, probe_samples
from .mii import DemoScores, demo_scores, effective_weighting
from .rta import RTA, DenseInverse, fit_hessian
from .score import episode_scores
from .store import FeatureStore, checkpoint_hash, episode_versions
from .timesteps import Timesteps, timestep_contributions

logger = logging.getLogger(__name__)


@dataclass
class InfluenceResult:
    demo_ids: list[str]
    rollout_ids: list[str]
    s: np.ndarray  # (m, n) S[j, i], rollouts x demos
    lengths: np.ndarray  # (n,) H_i
    scores: DemoScores
    hessian: RTA | DenseInverse
    skipped: dict[str, str] = field(default_factory=dict)  # episode id -> why it was left out
    featurized: int = 0  # episodes featurized by this call (the others came from the store)
    seconds: dict[str, float] = field(default_factory=dict)  # stage -> wall time (this rank)
    coverage: dict = field(default_factory=dict)  # influence.coverage.coverage_report
    # every demo's per-timestep contributions to scores.local / scores.cross (.timesteps)
    timesteps: Timesteps | None = None


def compute_influence(
    adapter: InfluenceAdapter,
    demos: EpisodeSource,
    rollouts: EpisodeSource,
    demo_tasks: Mapping[str, str],
    rollout_tasks: Mapping[str, str],
    returns: Mapping[str, int],
    cfg: InfluenceConfig,
    checkpoint: str | None = None,
    reducer: Reducer = LOCAL,
    min_rollouts: int = 1,
) -> InfluenceResult:
    """Score every demo against the labeled rollouts (Eq. 2 / Prop. 4.1 per ``cfg.mii``).

    ``returns`` maps rollout id -> +1 (success) / -1 (failure). ``checkpoint`` keys the
    feature store (default: ``checkpoint_hash(adapter.model)``), each episode's
    ``content_digest`` (when it has one) its entry. With a ``reducer`` over
    several ranks (``distributed.init_distributed``) each rank featurizes its shard of the
    episodes, the Hessian passes are summed over the ranks and every rank returns the result.
    An episode that cannot be featurized is left out and named in ``skipped``; ``ValueError``
    when no demo or fewer than ``min_rollouts`` rollouts are left.
    """
    device = resolve_device(cfg.runtime.device, int(os.environ.get("LOCAL_RANK", "0")))
    adapter.model.to(device)
    featurizer = KroneckerFeaturizer(adapter.model, cfg.projection)
    demos = checked(featurizer, adapter, demos, cfg)
    ckpt = checkpoint or checkpoint_hash(adapter.model)

    def store(objective: str, episodes: EpisodeSource) -> FeatureStore:
        return FeatureStore(cfg.store.root, ckpt, objective, cfg.projection, cfg.featurize,
                            featurizer.feature_dim, episode_versions(episodes), cfg.store)

    if reducer.world_size > 1:  # shards need every id up front
        demos, rollouts = (e if isinstance(e, Mapping) else dict(e) for e in (demos, rollouts))
    # rollout_loss: the rollouts' own flow-matching loss on the chunks they executed, i.e. the
    # training objective evaluated on rollout samples (its own store key).
    rollout_loss = cfg.featurize.test_quantity == "rollout_loss"
    t0 = time.perf_counter()
    f = _featurize(adapter, demos, rollouts, cfg, featurizer, store, reducer, rollout_loss)
    train, test, demo_ids, rollout_ids, only = f.train, f.test, f.demo_ids, f.rollout_ids, f.only
    if not demo_ids or len(rollout_ids) < min_rollouts:
        raise ValueError(
            f"{len(demo_ids)} demos and {len(rollout_ids)} rollouts could be featurized "
            f"(at least 1 and {min_rollouts} needed): {list(f.skipped.values())[:3]}"
        )
    missing = [e for e in rollout_ids if e not in returns] + [
        e for e in demo_ids if e not in demo_tasks] + [
        e for e in rollout_ids if e not in rollout_tasks]
    if missing:
        raise ValueError(f"episodes without a task or return label: {missing[:5]}")
    check_index(train, demo_ids, only, reducer)
    check_index(test, rollout_ids, only, reducer)
    t1 = time.perf_counter()
    own_demos = [e for e in demo_ids if only is None or e in only]
    dev = compute_device(device)
    hessian = fit_hessian(lambda: train.iter_blocks(own_demos, cfg.store.block_rows),
                          cfg.hessian, reducer, featurizer.feature_dim, dev)
    phi_te = summed_features(test, rollout_ids, only, reducer)
    phi_tr = summed_features(train, demo_ids, only, reducer)
    # Psi = -grad f^T H^-1 grad L (Eq. if_classic / app_action_inf_sf): the change of f when z
    # is upweighted. episode_scores is bilinear without that minus, so square_flow (f = f_sf)
    # takes it here; rollout_loss scores f = -L(rollout chunks), whose two minus signs cancel
    # (the decrease of the rollout's own loss, CUPID's sign).
    sign = 1.0 if rollout_loss else -1.0
    s = sign * episode_scores(hessian, phi_te, phi_tr, dev)
    lengths = np.array([train.rows(e).shape[0] for e in demo_ids], dtype=np.float64)
    r = np.array([returns[e] for e in rollout_ids], dtype=np.float64)
    dtasks, rtasks = [demo_tasks[e] for e in demo_ids], [rollout_tasks[e] for e in rollout_ids]
    scores = demo_scores(s, r, lengths, dtasks, rtasks, cfg.mii)
    # Eq. 2 before its sum over the demo's samples: from the same rows and M, no second pass
    timesteps = timestep_contributions(hessian, phi_te, train, demo_ids, lengths, r, dtasks,
                                       rtasks, effective_weighting(cfg.mii.returns, r), sign,
                                       own_demos, reducer)
    seconds = {"featurize": t1 - t0, "hessian_and_scores": time.perf_counter() - t1}
    logger.info("scored %d demos against %d rollouts (%s)", len(demo_ids), len(rollout_ids),
                cfg.mii.method)
    return InfluenceResult(demo_ids, rollout_ids, s, lengths, scores, hessian, f.skipped,
                           f.featurized, seconds, featurizer.report, timesteps)


def checked(featurizer: KroneckerFeaturizer, adapter: InfluenceAdapter, demos: EpisodeSource,
            cfg: InfluenceConfig) -> EpisodeSource:
    """Exclude the layers that cannot be projected (``KroneckerFeaturizer.check`` on the first
    demo's first samples) before any store is keyed by the feature dimension; the demos to use
    from then on (an iterator's first item put back)."""
    samples, demos = probe_samples(adapter, demos, min(4, cfg.featurize.batch_size))
    if samples:
        try:
            featurizer.check(adapter, samples, cfg.featurize.num_draws, cfg.featurize.seed)
        except (TypeError, IndexError, KeyError, ArithmeticError, RuntimeError) as exc:
            logger.warning("layer check skipped, the probe sample failed: %s: %s",
                           type(exc).__name__, exc)
    return demos


@dataclass
class _Features:
    """The feature stores of one call and the ids featurized into them."""

    train: FeatureStore
    test: FeatureStore
    demo_ids: list[str]
    rollout_ids: list[str]
    only: set[str] | None  # this rank's shard (None: one process)
    skipped: dict[str, str]
    featurized: int


def _featurize(
    adapter: InfluenceAdapter, demos: EpisodeSource, rollouts: EpisodeSource,
    cfg: InfluenceConfig, featurizer: KroneckerFeaturizer,
    store: Callable[[str, EpisodeSource], FeatureStore], reducer: Reducer, rollout_loss: bool,
) -> _Features:
    """Per-sample features (Eq. 5) of the demos (training loss) and rollouts (test quantity)
    into their stores, this rank's shard only; ids another rank failed on are skipped."""
    mine = {e for src in (demos, rollouts) if isinstance(src, Mapping)
            for e in shard(list(src), reducer.rank, reducer.world_size)}
    only = mine if reducer.world_size > 1 else None
    if reducer.rank == 0:  # rank 0 writes the manifests before the others open the stores
        store("training_loss", demos), store("rollout_loss" if rollout_loss else "test_quantity",
                                             rollouts)
    reducer.barrier()
    train = store("training_loss", demos)
    test = store("rollout_loss" if rollout_loss else "test_quantity", rollouts)
    skipped: dict[str, str] = {}
    done: list[str] = []
    demo_ids = featurize_episodes(adapter, demos, "training_loss", train, featurizer,
                                  cfg.featurize, only, skipped=skipped, featurized=done)
    rollout_ids = featurize_episodes(adapter, rollouts,
                                     "training_loss" if rollout_loss else "test_quantity", test,
                                     featurizer, cfg.featurize, only, skipped=skipped,
                                     featurized=done)
    if reducer.world_size > 1:  # another rank's skips: ids its shard left out of the store
        reducer.barrier()
        for ids, st in ((demo_ids, train), (rollout_ids, test)):
            for eid in [e for e in ids if not st.has(e)]:
                skipped.setdefault(eid, "featurization failed on another rank")
                ids.remove(eid)
    return _Features(train, test, demo_ids, rollout_ids, only, skipped, len(done))
