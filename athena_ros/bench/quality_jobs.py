"""The jobs of ``bench quality``: per-seed preparation (dataset, full-data policy, labeled
rollouts, every method's curation) and per-subset retraining + evaluation, in a process pool.

Every output is written atomically into the work directory and a job whose output exists is
skipped, so an interrupted run resumes where it stopped.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
import time
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Any

from .quality_curations import curate_seed, init_process, reselect, write_json
from .quality_defs import EVAL_BATCH, EVAL_SEED, ROLLOUT_SEED_BASE, tag

logger = logging.getLogger(__name__)


def run_jobs(s: dict[str, Any]) -> int:
    """Per-seed preparation, then every subset's train + eval, in one process pool."""
    import multiprocessing as mp

    from athena_ros import progress

    work = Path(s["work"])
    failures = 0
    bar = progress.bar(desc="quality jobs", unit="job")
    with ProcessPoolExecutor(s["jobs"], mp_context=mp.get_context("spawn"),
                             initializer=init_process, initargs=(progress.enabled(),)) as pool:
        pending: dict[Future, str] = {}

        def submit_subsets(seed: int) -> None:
            specs = subset_specs(work, s, seed)
            for spec in specs:
                pending[pool.submit(subset_job, spec)] = spec["name"]
            bar.total = (bar.total or 0) + len(specs)
            bar.refresh()

        # Seeds finish in order: a seed's subsets are queued when its preparation is done,
        # before the preparation of the next seed that is not yet started.
        queue = []
        for seed in s["seeds"]:
            if prepared(work / f"seed{seed}", s):
                submit_subsets(seed)
            else:
                queue.append(seed)
                bar.total = (bar.total or 0) + 1

        def submit_prep() -> None:
            if queue:
                seed = queue.pop(0)
                # The only job of the run (a one-seed signal study) may use every core.
                spare = s["jobs"] if not queue and not pending else 1
                pending[pool.submit(prep_job, {**s, "seed": seed, "prep_workers": spare})] = \
                    f"prep seed {seed}"

        for _ in range(min(s["jobs"], len(queue))):
            submit_prep()
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                name = pending.pop(fut)
                bar.update()
                try:
                    result = fut.result()
                except Exception:
                    failures += 1
                    logger.exception("job %s failed", name)
                    if name.startswith("prep seed "):
                        submit_prep()
                    continue
                logger.info("done %s: %s", name, json.dumps(result))
                if name.startswith("prep seed "):
                    submit_subsets(int(name.rsplit(" ", 1)[1]))
                    submit_prep()
    bar.close()
    return failures


def prepared(seed_dir: Path, s: dict[str, Any]) -> bool:
    return (seed_dir / "demos.json").exists() and all(
        (seed_dir / "curation" / f"{tag(m, r)}.json").exists()
        for m in s["methods"] for r in s["rhos"])


def subset_specs(work: Path, s: dict[str, Any], seed: int) -> list[dict[str, Any]]:
    """The retraining jobs of one seed not yet done (none in a signal-only run)."""
    if not s.get("retrain", True):
        return []
    seed_dir = work / f"seed{seed}"
    names = ["full"] + [tag(m, r) for r, m in retrained(s)]
    return [{**s, "seed": seed, "name": f"seed{seed}/{n}", "tag": n,
             "seed_dir": str(seed_dir)}
            for n in names if not (seed_dir / "eval" / f"{n}.json").exists()]


def retrained(s: dict[str, Any]) -> list[tuple[float, str]]:
    """The (rho, method) subsets retrained: with pre-registered ratios (``method_rho``) each
    method named there at its own rho; else every method at the primary rho (the last of
    ``rhos``), only ``secondary_methods`` (all when unset) at the other ratios; only
    ``retrain_methods`` (all when unset) in either case."""
    second, only = s.get("secondary_methods"), s.get("retrain_methods")
    if (fixed := s.get("method_rho")) is not None:
        return sorted((fixed[m], m) for m in s["methods"]
                      if m in fixed and (only is None or m in only))
    return [(r, m) for r in s["rhos"] for m in s["methods"]
            if (r == s["rhos"][-1] or second is None or m in second)
            and (only is None or m in only)]


#: The curation policy keeps its last checkpoints, 500 steps apart (as ``bench decompose``),
#: for the checkpoint-ensemble ablation; writing them does not change the weights.
ENSEMBLE_KEEP, ENSEMBLE_EVERY = 3, 500


def _train(data: Path, ids: list[str] | None, out: Path, s: dict[str, Any],
           keep: int = 1) -> float:
    """Train (or finish training) one policy with the shared budget, keeping its last ``keep``
    checkpoints; returns train seconds."""
    from athena_ros.episodes import load_episodes
    from athena_ros.episodes.facts import KIND_DEMO
    from athena_ros.policy.base import resolve_init
    from athena_ros.policy.checkpoint import read_config
    from athena_ros.policy.config import PRESETS, PolicyConfig, TrainConfig
    from athena_ros.policy.train import train_policy

    if (out / "config.json").exists():
        config = read_config(out)
        if config.get("step") == s["steps"]:
            return float(config["train_seconds"])
    episodes, bad = load_episodes(data, ids, kind=KIND_DEMO)
    if bad:
        raise RuntimeError(f"{data}: unreadable demos {[b.error for b in bad][:3]}")
    # The full task vocabulary for every subset, so a subset that lost a task still has it.
    policy_cfg = PolicyConfig(**PRESETS[s["preset"]], tasks=tuple(s["tasks"]))
    spacing = min(ENSEMBLE_EVERY, max(1, s["steps"] // keep))  # a tiny budget still has K
    every = {"keep_checkpoints": keep, "checkpoint_every": spacing} if keep > 1 else {}
    train_cfg = TrainConfig(steps=s["steps"], batch_size=s["batch_size"], seed=s["seed"],
                            state_noise=s["state_noise"], ema=s["ema"], threads=1, **every)
    init = resolve_init(s.get("init", "scratch"), progress=False)  # the base: built once
    train_policy(episodes, out, policy_cfg, train_cfg, resume=True, progress=False, init=init)
    return float(read_config(out)["train_seconds"])


def seed_twins(seed_dir: Path, s: dict[str, Any], seed: int, count: int) -> list[Path]:
    """The curation policy's ``count`` - 1 twins, for the seed-ensemble ablations: trained on
    the same demos with training seeds ``seed`` + 1, + 2, ... (``ckpt/full_seed2``, ...);
    trained on first use, reused after."""
    twins = []
    for k in range(2, count + 1):
        out = seed_dir / "ckpt" / f"full_seed{k}"
        _train(seed_dir / "data", None, out, {**s, "seed": seed + k - 1})
        twins.append(out)
    return twins


#: The screened ranking whose kept demos train the second-stage curation policy.
SCREEN = "athena_outlier"


def screened_policy(seed_dir: Path, s: dict[str, Any], seed: int) -> tuple[Path, Path]:
    """A second-stage curation policy and its rollouts: trained on the demos the screened
    ranking keeps at its pre-registered rho (the shipped ``config/quality_rho.yaml``), with
    the shared budget, then rolled out on the same rollout seeds as the first policy; both
    made on first use, reused after. Returns (checkpoint, rollout dataset directory)."""
    from athena_ros.curation.job import CurationOutcome
    from athena_ros.curation.methods.registry import ratio_of
    from athena_ros.policy.evaluate import evaluate

    rho = ratio_of(SCREEN, s.get("rho_file"))
    curated = sorted((seed_dir / "curation").glob(f"{SCREEN}_*.json"))
    if not curated:
        raise SystemExit(f"the screened_policy ablation needs the {SCREEN} curation: add "
                         f"{SCREEN} to --methods")
    outcome = reselect(CurationOutcome.from_dict(json.loads(curated[0].read_text())), rho)
    out = seed_dir / "ckpt" / f"screened_{rho:g}"
    _train(seed_dir / "data", [d.episode_id for d in outcome.demos if d.kept], out,
           {**s, "seed": seed})
    rollouts, marker = seed_dir / "screened_rollouts", seed_dir / "screened_rollouts.json"
    if not marker.exists():
        shutil.rmtree(rollouts, ignore_errors=True)  # an interrupted earlier attempt
        result = evaluate(out, s["tasks"], s["rollouts"], seed=ROLLOUT_SEED_BASE + 1000 * seed,
                          workers=1, save_rollouts=rollouts, progress=False)
        write_json(marker, result)
    return out, rollouts


def _dataset(s: dict[str, Any], data: Path) -> None:
    """The seed's demos: recorded from the defect mix, or copied from ``--dataset`` (the
    rollouts are written next to them, never into the user's dataset)."""
    from athena_ros.episodes import load_episodes
    from athena_ros.episodes.facts import KIND_DEMO
    from athena_ros.sim.record import record_dataset

    if not s.get("dataset"):
        record_dataset(data, s["tasks"], s["demos"], s["mix"], s["seed"])
        return
    demos, _ = load_episodes(s["dataset"], kind=KIND_DEMO)
    data.mkdir(parents=True, exist_ok=True)
    for d in demos:
        if not (data / d.path.name).exists():
            tmp = data / f".{d.path.name}.tmp"
            shutil.rmtree(tmp, ignore_errors=True)
            shutil.copytree(d.path, tmp)
            os.replace(tmp, data / d.path.name)


def prep_job(s: dict[str, Any]) -> dict[str, Any]:
    """Get the seed's dataset, train on all of it, label rollouts, curate with every method."""
    from athena_ros.episodes import load_episodes
    from athena_ros.episodes.facts import KIND_DEMO
    from athena_ros.influence.config import InfluenceConfig
    from athena_ros.policy.evaluate import evaluate

    seed, workers = s["seed"], s.get("prep_workers", 1)
    seed_dir = Path(s["work"]) / f"seed{seed}"
    data, full = seed_dir / "data", seed_dir / "ckpt" / "full"
    t0 = time.monotonic()
    _dataset(s, data)
    train_seconds = _train(data, None, full, s, keep=ENSEMBLE_KEEP)
    marker = seed_dir / "rollouts.json"
    if not marker.exists():
        for old in data.glob("rollout-*"):  # an interrupted earlier attempt
            shutil.rmtree(old)
        result = evaluate(full, s["tasks"], s["rollouts"], seed=ROLLOUT_SEED_BASE + 1000 * seed,
                          workers=workers, save_rollouts=data, progress=False)
        write_json(marker, result)
    cfg = InfluenceConfig.from_yaml(s["influence"])
    cfg = dataclasses.replace(
        cfg, store=dataclasses.replace(cfg.store, root=str((seed_dir / "features").resolve())),
        curation=dataclasses.replace(cfg.curation, seed=seed))
    loaded = load_episodes(data)  # read once for every method
    timings = curate_seed(seed_dir, data, full, cfg, list(s["methods"]), list(s["rhos"]), loaded,
                          workers)
    demos = [e for e in loaded[0] if e.kind == KIND_DEMO]
    truth = (json.loads(Path(s["truth"]).read_text()) if s.get("truth")
             else {d.episode_id: d.ground_truth.get("defect") for d in demos})
    write_json(seed_dir / "truth.json", {d.episode_id: truth[d.episode_id] for d in demos})
    write_json(seed_dir / "demos.json", {d.episode_id: {"task": d.task, "length": d.length,
                                                        "defect": truth[d.episode_id]}
                                         for d in demos})
    return {"seed": seed, "train_seconds": train_seconds, "curation_seconds": timings,
            "seconds": time.monotonic() - t0}


def subset_job(s: dict[str, Any]) -> dict[str, Any]:
    """Train the subset a curation kept (the full checkpoint for ``full``) and evaluate it."""
    from athena_ros.policy.evaluate import evaluate

    seed_dir = Path(s["seed_dir"])
    ckpt = seed_dir / "ckpt" / s["tag"]
    t0 = time.monotonic()
    if s["tag"] == "full":
        train_seconds = _train(seed_dir / "data", None, ckpt, s)
    else:
        outcome = json.loads((seed_dir / "curation" / f"{s['tag']}.json").read_text())
        ids = [d["episode_id"] for d in outcome["demos"] if d["kept"]]
        train_seconds = _train(seed_dir / "data", ids, ckpt, s)
    t1 = time.monotonic()
    result = evaluate(ckpt, s["tasks"], s["eval_episodes"], seed=EVAL_SEED, workers=1,
                      progress=False, batch=EVAL_BATCH)
    result.update(train_seconds=train_seconds, eval_seconds=time.monotonic() - t1)
    write_json(seed_dir / "eval" / f"{s['tag']}.json", result)
    return {"name": s["name"], "mean_success": result["mean_success"],
            "seconds": time.monotonic() - t0}
