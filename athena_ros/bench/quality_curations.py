"""The curation stage of one ``bench quality`` seed: every method's outcome at every rho, one
method after another, or in ``workers`` processes when the run has cores to spare.

ATHENA featurizes the demos and the rollouts into the seed's feature store. The other methods
that take the checkpoint (Global, CUPID-style, the screened ranking, self-influence) read
those features back, so they wait for it; Demo-SCORE, the offline scorers and the App. B.3
baselines need no features and run beside it. A method's scores depend only on the data, the
checkpoint and the store's content, so the outcomes are the same in either order.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import multiprocessing as mp
import os
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from pathlib import Path
from typing import TYPE_CHECKING, Any

from athena_ros.lifetime import die_with_parent

from .quality_defs import tag

if TYPE_CHECKING:
    from athena_ros.curation.job import CurationOutcome
    from athena_ros.influence.config import InfluenceConfig

#: The method whose curation fills the feature store that the other checkpoint methods read.
FEATURIZER = "athena"

#: A job process's copy of the seed's episodes, read once by the parent (``init_process``).
_loaded: tuple[list[Any], list[Any]] | None = None


def init_process(bars: bool, loaded: tuple[list[Any], list[Any]] | None = None) -> None:
    """A job process: it dies with its parent, takes the parent's progress switch
    (``--no-progress``), one torch thread, and the episodes the parent already read
    (curation jobs)."""
    import torch

    from athena_ros import progress

    die_with_parent()
    global _loaded
    _loaded = loaded
    progress.enable(bars)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: "
                        "%(message)s", datefmt="%H:%M:%S")
    torch.set_num_threads(1)


def write_json(path: Path, data: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=1) + "\n")
    os.replace(tmp, path)


def _paths(seed_dir: Path, method: str, rhos: list[float]) -> dict[float, Path]:
    return {rho: seed_dir / "curation" / f"{tag(method, rho)}.json" for rho in rhos}


def curate_method(seed_dir: Path, data: Path, method: str, rhos: list[float], checkpoint: Path,
                  cfg: InfluenceConfig, loaded: tuple[list[Any], list[Any]] | None = None,
                  ) -> float:
    """Curate with ``method`` once and write its outcome at every missing rho; seconds."""
    from athena_ros.curation.job import curate


    missing = {rho: p for rho, p in _paths(seed_dir, method, rhos).items() if not p.exists()}
    if not missing:
        return 0.0
    outcome = curate(data, method, next(iter(missing)), checkpoint=checkpoint, config=cfg,
                     loaded=loaded or _loaded)
    for rho, path in missing.items():
        write_json(path, reselect(outcome, rho).to_dict())
    return outcome.seconds


def curate_seed(seed_dir: Path, data: Path, checkpoint: Path, cfg: InfluenceConfig,
                methods: list[str], rhos: list[float], loaded: tuple[list[Any], list[Any]],
                workers: int = 1) -> dict[str, float]:
    """Every method not yet curated at every rho; returns each one's seconds."""
    from athena_ros import progress
    from athena_ros.curation import methods as registry

    todo = [m for m in methods
            if any(not p.exists() for p in _paths(seed_dir, m, rhos).values())]
    if workers <= 1 or len(todo) < 2:
        return {m: curate_method(seed_dir, data, m, rhos, checkpoint, cfg, loaded) for m in todo}
    readers = [m for m in todo if "policy" in registry.get(m).needs and m != FEATURIZER]
    first = [m for m in todo if m not in readers]  # the featurizer first, then the free ones
    first.sort(key=lambda m: m != FEATURIZER)
    seconds: dict[str, float] = {}
    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"),
                             initializer=init_process,
                             initargs=(progress.enabled(), loaded)) as pool:
        def submit(names: list[str]) -> dict[Future, str]:
            return {pool.submit(curate_method, seed_dir, data, m, rhos, checkpoint, cfg): m
                    for m in names}

        pending = submit(first if FEATURIZER in todo else first + readers)
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                name = pending.pop(fut)
                seconds[name] = fut.result()
                if name == FEATURIZER:
                    pending.update(submit(readers))
    return seconds


def reselect(outcome: CurationOutcome, rho: float) -> CurationOutcome:
    """The outcome at another ratio: scores do not depend on rho, so ``curate``'s own
    ``select`` over the same scores gives what ``curate(..., rho)`` would."""
    import numpy as np

    from athena_ros.curation.select import select

    sel = select([d.episode_id for d in outcome.demos],
                 np.array([d.score for d in outcome.demos]),
                 [d.task for d in outcome.demos], rho)
    kept = set(sel.kept)
    return dataclasses.replace(
        outcome, ratio=float(rho),
        demos=[dataclasses.replace(d, kept=d.episode_id in kept) for d in outcome.demos],
        tasks={t: {"total": sel.per_task_total[t], "kept": sel.per_task_kept[t]}
               for t in sel.per_task_total})
