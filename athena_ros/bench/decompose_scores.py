"""Score matrices S[j, i] for ``bench decompose``: one featurization per (model, draw set)
through the influence pipeline, and the union of several draw sets from their stored
features (the mean of the sets' per-sample features, exactly a featurization with all their
draws: the feature is linear in the per-draw gradients)."""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np


@dataclasses.dataclass
class Featurized:
    """The feature stores of one (model, draw set) and the episodes they hold, in order."""

    train: Any
    test: Any
    demo_ids: list[str]
    rollout_ids: list[str]
    meta: dict[str, Any]


class MeanStore:
    """The per-sample mean of several feature stores over the same samples (read-only)."""

    def __init__(self, stores: Sequence[Any]) -> None:
        self.stores = list(stores)
        self.feature_dim = self.stores[0].feature_dim

    def rows(self, episode_id: str) -> np.ndarray:
        return sum(np.asarray(st.rows(episode_id), dtype=np.float64)
                   for st in self.stores) / len(self.stores)

    def summed(self, episode_ids: Sequence[str]) -> np.ndarray:
        return sum(st.summed(episode_ids) for st in self.stores) / len(self.stores)

    def iter_blocks(self, episode_ids: Sequence[str], block_rows: int) -> Iterator[np.ndarray]:
        for blocks in zip(*(st.iter_blocks(episode_ids, block_rows) for st in self.stores),
                          strict=True):
            yield (sum(b.astype(np.float64) for b in blocks) / len(blocks)).astype(np.float32)


@functools.lru_cache(maxsize=2)
def _episodes(data: str) -> tuple[list[Any], list[Any]]:
    from athena_ros.episodes import load_episodes
    from athena_ros.episodes.facts import KIND_DEMO, KIND_ROLLOUT

    episodes, _ = load_episodes(data)
    demos = [e for e in episodes if e.kind == KIND_DEMO]
    rollouts = [e for e in episodes if e.kind == KIND_ROLLOUT and e.success is not None]
    return demos, rollouts


def _config(s: dict[str, Any], root: Path, draw_seed: int) -> Any:
    from athena_ros.influence.config import InfluenceConfig

    cfg = InfluenceConfig.from_yaml(s["influence"])
    return dataclasses.replace(
        cfg, store=dataclasses.replace(cfg.store, root=str(root)),
        featurize=dataclasses.replace(cfg.featurize, num_draws=s["draws"], seed=draw_seed))


def _save(out: Path, s_matrix: np.ndarray, lengths: np.ndarray, demos: list[Any],
          rollouts: list[Any], meta: dict[str, Any]) -> None:
    import json

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.stem}.tmp.npz")
    np.savez(tmp, s=s_matrix, lengths=lengths,
             demo_ids=np.array([d.episode_id for d in demos]),
             demo_tasks=np.array([d.task for d in demos]),
             rollout_ids=np.array([r.episode_id for r in rollouts]),
             rollout_tasks=np.array([r.task for r in rollouts]),
             returns=np.array([1 if r.success else -1 for r in rollouts]),
             meta=np.array(json.dumps(meta)))
    tmp.replace(out)


def featurized_s(seed_dir: Path, s: dict[str, Any], ckpt: Path, draw_seed: int, root: Path,
                 out: Path) -> Featurized:
    """Featurize (or find in the store) every demo and rollout of the seed on ``ckpt`` with
    draw set ``draw_seed``; save S to ``out`` unless it exists; the stores for unions."""
    from athena_ros.curation.job import checkpoint_id
    from athena_ros.influence.featurize import KroneckerFeaturizer
    from athena_ros.influence.pipeline import compute_influence
    from athena_ros.influence.store import FeatureStore
    from athena_ros.policy.adapter import FlowMatchingAdapter

    demos, rollouts = _episodes(str(seed_dir / "data"))
    cfg = _config(s, root, draw_seed)
    adapter = FlowMatchingAdapter.from_checkpoint(str(ckpt))
    ckpt_id = checkpoint_id(ckpt)
    meta: dict[str, Any] = {"checkpoint": str(ckpt), "draw_seed": draw_seed,
                            "draws": s["draws"]}
    dim = KroneckerFeaturizer(adapter.model, cfg.projection).feature_dim
    objective = ("rollout_loss" if cfg.featurize.test_quantity == "rollout_loss"
                 else "test_quantity")

    def store(obj: str, episodes: list[Any]) -> FeatureStore:
        return FeatureStore(cfg.store.root, ckpt_id, obj, cfg.projection, cfg.featurize, dim,
                            {e.episode_id: e.content_digest for e in episodes}, cfg.store)

    train, test = store("training_loss", demos), store(objective, rollouts)
    complete = all(train.has(d.episode_id) for d in demos) and all(
        test.has(r.episode_id) for r in rollouts)
    if not out.exists() or not complete:  # a union needs the features of its parts
        t0, c0 = time.monotonic(), time.process_time()
        result = compute_influence(
            adapter, {d.episode_id: d for d in demos}, {r.episode_id: r for r in rollouts},
            {d.episode_id: d.task for d in demos}, {r.episode_id: r.task for r in rollouts},
            {r.episode_id: 1 if r.success else -1 for r in rollouts}, cfg, checkpoint=ckpt_id)
        if result.skipped or result.demo_ids != [d.episode_id for d in demos]:
            raise RuntimeError(f"{ckpt}: episodes left out: {list(result.skipped.items())[:3]}")
        meta.update(seconds=result.seconds, wall=time.monotonic() - t0,
                    cpu=time.process_time() - c0,
                    featurized=result.featurized,
                    samples=int(result.lengths.sum()) + sum(len(r.actions) for r in rollouts))
        if not out.exists():
            _save(out, result.s, result.lengths, demos, rollouts, meta)
    return Featurized(train, test,
                      [d.episode_id for d in demos], [r.episode_id for r in rollouts],
                      {**meta, "influence": s["influence"]})


def union_s(parts: Sequence[Featurized], s: dict[str, Any], seed_dir: Path, out: Path) -> None:
    """S of the union of the parts' draw sets, from their stored features; saved to ``out``."""
    from athena_ros.influence.config import InfluenceConfig
    from athena_ros.influence.rta import fit_hessian
    from athena_ros.influence.score import episode_scores

    if out.exists():
        return
    cfg = InfluenceConfig.from_yaml(s["influence"])
    train, test = MeanStore([p.train for p in parts]), MeanStore([p.test for p in parts])
    demo_ids, rollout_ids = parts[0].demo_ids, parts[0].rollout_ids
    t0 = time.monotonic()
    hessian = fit_hessian(lambda: train.iter_blocks(demo_ids, cfg.store.block_rows),
                          cfg.hessian, dim=train.feature_dim)
    # the pipeline's sign: rollout_loss scores the decrease of the rollouts' own loss
    sign = 1.0 if cfg.featurize.test_quantity == "rollout_loss" else -1.0
    s_matrix = sign * episode_scores(hessian, test.summed(rollout_ids), train.summed(demo_ids))
    demos, rollouts = _episodes(str(seed_dir / "data"))
    if [d.episode_id for d in demos] != demo_ids or [r.episode_id for r in rollouts] != (
            rollout_ids):
        raise RuntimeError(f"{seed_dir}: the draw sets hold other episodes than the dataset")
    lengths = np.array([parts[0].train.rows(e).shape[0] for e in demo_ids], dtype=np.float64)
    _save(out, s_matrix, lengths, demos, rollouts,
          {"union_of": [p.meta["draw_seed"] for p in parts], "draws": s["draws"] * len(parts),
           "hessian_and_scores_seconds": time.monotonic() - t0})


def draw_costs(seed_dir: Path, s: dict[str, Any], draws: Sequence[int] = (4, 8, 16, 32),
               episodes: int = 6) -> dict[str, Any]:
    """CPU seconds per 1000 samples of featurizing demos with M draws in one pass (the first
    ``episodes`` demos on the full-data policy; process CPU time, robust to a shared machine)."""
    import torch

    from athena_ros.influence.featurize import KroneckerFeaturizer
    from athena_ros.policy.adapter import FlowMatchingAdapter

    demos, _ = _episodes(str(seed_dir / "data"))
    cfg = _config(s, seed_dir / "unused", 0)
    adapter = FlowMatchingAdapter.from_checkpoint(str(seed_dir / "ckpt" / "full"))
    featurizer = KroneckerFeaturizer(adapter.model, cfg.projection)
    samples = [x for d in demos[:episodes] for x in adapter.episode_samples(d)]
    out: dict[str, Any] = {"samples": len(samples), "batch_size": cfg.featurize.batch_size,
                           "threads": torch.get_num_threads()}
    for m in draws:
        c0 = time.process_time()
        for start in range(0, len(samples), cfg.featurize.batch_size):
            featurizer.features(adapter, samples[start:start + cfg.featurize.batch_size],
                                "training_loss", m, 0)
        out[f"M={m}"] = 1000 * (time.process_time() - c0) / len(samples)
    return out
