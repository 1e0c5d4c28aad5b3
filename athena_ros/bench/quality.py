"""``athena-ros bench quality``: curated subsets against full data in simulation (Sec. 5, Fig. 4).

Per seed: record the defect mix of ``config/sim_tasks.yaml`` (``record-sim``), train the
full-data multi-task policy, run labeled rollouts of it (the simulator's success check), curate
with every method of ``curation.job`` (ATHENA = MII, Global = Eq. 2 without MII, and the App. B.3
baselines) at each filtering ratio rho (fraction removed), retrain every subset with the same
budget (steps, batch, seed) and evaluate it on the same evaluation seeds. Outputs: success per
method and rho (mean over seeds, pooled 95% Wilson interval, seed t-interval), demos kept per task
(Fig. 9: does Global collapse tasks?), and precision / recall of removing the harmful defective
demos (jitter, sloppy) against the simulator's ground truth, which the curator never reads.

Everything lands in a work directory and a stage is skipped when its output exists, so an
interrupted run resumes where it stopped. Jobs (per-seed preparation; per-subset train + eval)
run in a pool of ``--jobs`` processes with one torch thread each.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import os
import shutil
import time
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from pathlib import Path
from typing import TYPE_CHECKING, Any

from . import common, sections

if TYPE_CHECKING:
    from athena_ros.curation.job import CurationOutcome

logger = logging.getLogger(__name__)

HEADING = "Curation quality in simulation"
METHODS = ("athena", "global", "random", "oracle", "tss", "distillation")
HARMFUL = ("jitter", "sloppy")  # hesitation is harmless (longer), mode_mix a valid strategy
DEFECT_ORDER = ("clean", "jitter", "hesitation", "sloppy", "mode_mix")
ROLLOUT_SEED_BASE = 500_000  # curation rollouts: far from eval seeds 0.. and demo seeds 1e6..
EVAL_SEED = 0  # every policy is evaluated on the same episodes (paired comparison)
EVAL_BATCH = 25  # evaluation episodes of a task run in lockstep, chunks sampled in one batch
ALL_TASKS = ("lift_right", "lift_left", "transfer_cube", "place_on_target")

#: Mode -> settings; the CLI flags override the full mode's values.
MODES: dict[str, dict[str, Any]] = {
    "full": {"tasks": list(ALL_TASKS), "demos": 50, "rollouts": 20, "eval_episodes": 50,
             "seeds": [0, 1, 2], "rhos": [0.1, 0.25, 0.5], "preset": "small", "steps": 6000,
             "batch_size": 128, "state_noise": None},  # None: TrainConfig's default
    # full: 57 trainings + 11,400 evaluation episodes in <= 2 h on 2 cores; 6000 x 128 is 3/8
    # of TrainConfig's budget (RESULTS.md: what it costs in success)
    "quick": {"tasks": list(ALL_TASKS), "demos": 10, "rollouts": 5, "eval_episodes": 10,
              "seeds": [0], "rhos": [0.1, 0.25, 0.5], "preset": "tiny", "steps": 300,
              "batch_size": 128, "state_noise": None},
    "tiny": {"tasks": ["lift_right", "lift_left"], "demos": 4, "rollouts": 2, "eval_episodes": 2,
             "seeds": [0], "rhos": [0.5], "preset": "tiny", "steps": 30, "batch_size": 32,
             "state_noise": None},
}
_FLAGS = ("tasks", "demos", "rollouts", "eval_episodes", "seeds", "rhos", "preset", "steps",
          "batch_size", "state_noise")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    common.add_common_arguments(parser, "quality")
    parser.add_argument("--tiny", action="store_true",
                        help="Smoke-test configuration (2 tasks, 4 demos each, one rho).")
    parser.add_argument("--work", default=None,
                        help="Work directory (datasets, checkpoints, evaluations; resumable). "
                             "Default build/bench/quality[_quick|_tiny].")
    parser.add_argument("--tasks", nargs="+", default=None, help="Tasks (>= 4 for the paper).")
    parser.add_argument("--demos", type=int, default=None, help="Demos per task.")
    parser.add_argument("--rollouts", type=int, default=None,
                        help="Labeled rollouts per task of the full-data policy, for curation.")
    parser.add_argument("--eval-episodes", type=int, default=None,
                        help="Evaluation episodes per task of every trained policy.")
    parser.add_argument("--seeds", type=int, nargs="+", default=None,
                        help="Seeds: dataset, training and Random baseline seed of a repetition.")
    parser.add_argument("--rhos", type=float, nargs="+", default=None,
                        help="Filtering ratios (fraction of demos removed).")
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    parser.add_argument("--preset", default=None, help="Policy preset: tiny | small | large.")
    parser.add_argument("--steps", type=int, default=None,
                        help="Training steps of every policy (the same budget for all).")
    parser.add_argument("--batch-size", type=int, default=None, help="Training batch size.")
    parser.add_argument("--state-noise", type=float, default=None,
                        help="Training arm-state noise (rad); default TrainConfig's.")
    parser.add_argument("--mix", default=None,
                        help="Defect mix YAML (default config/sim_tasks.yaml).")
    parser.add_argument("--influence", default="config/influence.yaml",
                        help="Influence engine config (projection, draws, RTA, MII).")
    parser.add_argument("--jobs", type=int, default=2,
                        help="Worker processes (one torch thread each); <= the free cores.")
    parser.add_argument("--report-only", action="store_true",
                        help="Only aggregate what the work directory holds (a running or "
                             "interrupted run); no training or evaluation.")


def _mode(args: argparse.Namespace) -> str:
    return "tiny" if args.tiny else "quick" if args.quick else "full"


def settings(args: argparse.Namespace) -> dict[str, Any]:
    """The effective configuration: the mode's defaults, updated by explicit flags."""
    from athena_ros.policy.config import TrainConfig
    from athena_ros.sim.dataset import default_config_path

    mode = _mode(args)
    s = dict(MODES[mode])
    s.update({k: getattr(args, k) for k in _FLAGS if getattr(args, k) is not None})
    for key in ("steps", "batch_size", "state_noise"):
        if s[key] is None:
            s[key] = getattr(TrainConfig(), key)
    s.update(mode=mode, methods=list(args.methods), jobs=args.jobs,
             mix=os.path.relpath(args.mix or default_config_path()), influence=str(args.influence),
             work=str(args.work or f"build/bench/quality{'' if mode == 'full' else '_' + mode}"))
    return s


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: "
                        "%(message)s", datefmt="%H:%M:%S")
    s = settings(args)
    if args.out == "build/bench/quality.json" and s["mode"] != "full":
        args.out = f"build/bench/quality_{s['mode']}.json"
    work = Path(s["work"])
    work.mkdir(parents=True, exist_ok=True)
    check_work(work, s)
    (work / "settings.json").write_text(json.dumps(s, indent=1) + "\n")
    t0 = time.monotonic()
    failures = 0 if args.report_only else _run_jobs(s)
    payload = {**common.header(common.command_line()), "settings": s,
               "wall_seconds": time.monotonic() - t0, "failed_jobs": failures,
               **aggregate(work, s)}
    payload["plots"] = plots(payload, Path(args.out).with_suffix(""))
    common.write_json(args.out, payload)
    if args.results:
        sections.update_mode_sections(
            args.results, HEADING, args.out,
            {"full": "build/bench/quality.json", "quick": "build/bench/quality_quick.json"},
            markdown, payload)
    return 1 if failures else 0


#: Settings that shape the stored datasets, checkpoints and evaluations of a work directory.
_STORED = ("tasks", "demos", "rollouts", "eval_episodes", "preset", "steps", "batch_size",
           "state_noise", "mix", "influence")


def check_work(work: Path, s: dict[str, Any]) -> None:
    """Refuse to resume a work directory made with other settings (seeds, rhos and methods
    may change: their outputs are separate)."""
    path = work / "settings.json"
    if not path.exists():
        return
    old = json.loads(path.read_text())

    def norm(key: str, value: Any) -> Any:
        return os.path.realpath(value) if key in ("mix", "influence") and value else value

    diff = {k: (old.get(k), s[k]) for k in _STORED if norm(k, old.get(k)) != norm(k, s[k])}
    if diff:
        raise SystemExit(f"{work} holds a run with other settings {diff} (stored, requested); "
                         "choose another --work or delete it")


# --- jobs ----------------------------------------------------------------------------------


def _run_jobs(s: dict[str, Any]) -> int:
    """Per-seed preparation, then every subset's train + eval, in one process pool."""
    import multiprocessing as mp

    from tqdm import tqdm

    work = Path(s["work"])
    failures = 0
    bar = tqdm(desc="quality jobs", unit="job", dynamic_ncols=True)
    with ProcessPoolExecutor(s["jobs"], mp_context=mp.get_context("spawn"),
                             initializer=_init_pool) as pool:
        pending: dict[Future, str] = {}

        def submit_subsets(seed: int) -> None:
            for spec in _subset_specs(work, s, seed):
                pending[pool.submit(_subset_job, spec)] = spec["name"]
            bar.total = (bar.total or 0) + len(_subset_specs(work, s, seed))
            bar.refresh()

        # Seeds finish in order: a seed's subsets are queued when its preparation is done,
        # before the preparation of the next seed that is not yet started.
        queue = []
        for seed in s["seeds"]:
            if _prepared(work / f"seed{seed}", s):
                submit_subsets(seed)
            else:
                queue.append(seed)
                bar.total = (bar.total or 0) + 1

        def submit_prep() -> None:
            if queue:
                seed = queue.pop(0)
                pending[pool.submit(_prep_job, {**s, "seed": seed})] = f"prep seed {seed}"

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


def _init_pool() -> None:
    import torch

    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: "
                        "%(message)s", datefmt="%H:%M:%S")
    torch.set_num_threads(1)


def _tag(method: str, rho: float) -> str:
    return f"{method}_{rho:g}"


def _prepared(seed_dir: Path, s: dict[str, Any]) -> bool:
    return (seed_dir / "truth.json").exists() and all(
        (seed_dir / "curation" / f"{_tag(m, r)}.json").exists()
        for m in s["methods"] for r in s["rhos"])


def _subset_specs(work: Path, s: dict[str, Any], seed: int) -> list[dict[str, Any]]:
    seed_dir = work / f"seed{seed}"
    names = ["full"] + [_tag(m, r) for r in s["rhos"] for m in s["methods"]]
    return [{**s, "seed": seed, "name": f"seed{seed}/{n}", "tag": n,
             "seed_dir": str(seed_dir)}
            for n in names if not (seed_dir / "eval" / f"{n}.json").exists()]


def _write_json(path: Path, data: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=1) + "\n")
    os.replace(tmp, path)


def _train(data: Path, ids: list[str] | None, out: Path, s: dict[str, Any]) -> float:
    """Train (or finish training) one policy with the shared budget; returns train seconds."""
    from athena_ros.episodes import load_episodes
    from athena_ros.episodes.facts import KIND_DEMO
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
    train_cfg = TrainConfig(steps=s["steps"], batch_size=s["batch_size"], seed=s["seed"],
                            state_noise=s["state_noise"], threads=1)
    train_policy(episodes, out, policy_cfg, train_cfg, resume=True, progress=False)
    return float(read_config(out)["train_seconds"])


def _prep_job(s: dict[str, Any]) -> dict[str, Any]:
    """Record the seed's dataset, train on all of it, label rollouts, curate with every method."""
    from athena_ros.curation.job import curate
    from athena_ros.episodes import load_episodes, record_sim
    from athena_ros.episodes.facts import KIND_DEMO
    from athena_ros.influence.config import InfluenceConfig
    from athena_ros.policy.evaluate import evaluate

    seed = s["seed"]
    seed_dir = Path(s["work"]) / f"seed{seed}"
    data, full = seed_dir / "data", seed_dir / "ckpt" / "full"
    t0 = time.monotonic()
    record_sim.run(argparse.Namespace(tasks=s["tasks"], episodes=s["demos"], out=data,
                                      mix=s["mix"], seed=seed))
    train_seconds = _train(data, None, full, s)
    marker = seed_dir / "rollouts.json"
    if not marker.exists():
        for old in data.glob("rollout-*"):  # an interrupted earlier attempt
            shutil.rmtree(old)
        result = evaluate(full, s["tasks"], s["rollouts"], seed=ROLLOUT_SEED_BASE + 1000 * seed,
                          workers=1, save_rollouts=data, progress=False)
        _write_json(marker, result)
    cfg = InfluenceConfig.from_yaml(s["influence"])
    cfg = dataclasses.replace(
        cfg, store=dataclasses.replace(cfg.store, root=str(seed_dir / "features")),
        curation=dataclasses.replace(cfg.curation, seed=seed))
    for method in s["methods"]:
        paths = {rho: seed_dir / "curation" / f"{_tag(method, rho)}.json" for rho in s["rhos"]}
        missing = [rho for rho, path in paths.items() if not path.exists()]
        if missing:
            outcome = curate(data, method, missing[0], checkpoint=full, config=cfg)
            for rho in missing:
                _write_json(paths[rho], reselect(outcome, rho).to_dict())
    demos, _ = load_episodes(data, kind=KIND_DEMO)
    _write_json(seed_dir / "truth.json", {d.episode_id: d.ground_truth.get("defect")
                                          for d in demos})
    return {"seed": seed, "train_seconds": train_seconds, "seconds": time.monotonic() - t0}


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


def _subset_job(s: dict[str, Any]) -> dict[str, Any]:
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
    _write_json(seed_dir / "eval" / f"{s['tag']}.json", result)
    return {"name": s["name"], "mean_success": result["mean_success"],
            "seconds": time.monotonic() - t0}


# --- aggregation ---------------------------------------------------------------------------


def wilson(successes: int, n: int) -> list[float]:
    from athena_ros.policy.evaluate import wilson_interval

    return list(wilson_interval(successes, n))


def seed_interval(values: list[float]) -> list[float] | None:
    """95% Student-t interval of the mean over seeds (None for fewer than 2 seeds)."""
    import numpy as np
    from scipy import stats

    if len(values) < 2:
        return None
    m, sd = float(np.mean(values)), float(np.std(values, ddof=1))
    half = float(stats.t.ppf(0.975, len(values) - 1)) * sd / math.sqrt(len(values))
    return [m - half, m + half]


def _success_cell(evals: list[dict[str, Any]], tasks: list[str]) -> dict[str, Any]:
    """Mean success over seeds (each seed: mean over tasks), pooled Wilson and seed intervals."""
    per_seed = [e["mean_success"] for e in evals]
    k = sum(e["tasks"][t]["successes"] for e in evals for t in tasks)
    n = sum(e["tasks"][t]["episodes"] for e in evals for t in tasks)
    return {
        "seeds": len(evals), "mean": sum(per_seed) / len(per_seed), "per_seed": per_seed,
        "successes": k, "trials": n, "wilson95": wilson(k, n),
        "seed_t95": seed_interval(per_seed),
        "per_task": {t: sum(e["tasks"][t]["success_rate"] for e in evals) / len(evals)
                     for t in tasks},
    }


def removal_stats(outcome: dict[str, Any], truth: dict[str, str]) -> dict[str, Any]:
    """Precision / recall of the removed set against the harmful demos (ground truth)."""
    removed = {d["episode_id"] for d in outcome["demos"] if not d["kept"]}
    harmful = {e for e, d in truth.items() if d in HARMFUL}
    hit = len(removed & harmful)
    by_defect = {}
    for defect in DEFECT_ORDER:
        ids = {e for e, d in truth.items() if d == defect}
        if ids:
            by_defect[defect] = len(removed & ids) / len(ids)
    return {
        "removed": len(removed), "harmful": len(harmful), "removed_harmful": hit,
        "precision": hit / len(removed) if removed else 0.0,
        "recall": hit / len(harmful) if harmful else 0.0,
        "removed_fraction_by_defect": by_defect,
    }


def aggregate(work: Path, s: dict[str, Any]) -> dict[str, Any]:
    """Summaries over whatever seeds / subsets have finished in ``work``."""
    tasks = s["tasks"]
    runs: list[dict[str, Any]] = []
    evals: dict[str, list[dict[str, Any]]] = {}
    truth_counts: dict[str, dict[str, int]] = {}
    for seed in s["seeds"]:
        seed_dir = work / f"seed{seed}"
        truth_path = seed_dir / "truth.json"
        truth = json.loads(truth_path.read_text()) if truth_path.exists() else {}
        for d in truth.values():
            truth_counts.setdefault(str(seed), {}).setdefault(d, 0)
            truth_counts[str(seed)][d] += 1
        full_eval = seed_dir / "eval" / "full.json"
        if full_eval.exists():
            e = json.loads(full_eval.read_text())
            evals.setdefault("full", []).append(e)
            runs.append({"seed": seed, "method": "full", "rho": 0.0,
                         "mean_success": e["mean_success"],
                         "train_seconds": e.get("train_seconds")})
        rollouts = seed_dir / "rollouts.json"
        for method in s["methods"]:
            for rho in s["rhos"]:
                tag = _tag(method, rho)
                cur = seed_dir / "curation" / f"{tag}.json"
                if not cur.exists() or not truth:
                    continue
                outcome = json.loads(cur.read_text())
                row: dict[str, Any] = {
                    "seed": seed, "method": method, "rho": rho,
                    "kept_per_task": {t: c["kept"] for t, c in outcome["tasks"].items()},
                    "total_per_task": {t: c["total"] for t, c in outcome["tasks"].items()},
                    "curation_seconds": outcome["seconds"],
                    **removal_stats(outcome, truth),
                }
                ev = seed_dir / "eval" / f"{tag}.json"
                if ev.exists():
                    e = json.loads(ev.read_text())
                    evals.setdefault(tag, []).append(e)
                    row.update(mean_success=e["mean_success"],
                               success_per_task={t: e["tasks"][t]["success_rate"]
                                                 for t in tasks},
                               train_seconds=e.get("train_seconds"))
                runs.append(row)
        if rollouts.exists():
            r = json.loads(rollouts.read_text())
            runs.append({"seed": seed, "method": "rollouts", "rho": 0.0,
                         "mean_success": r["mean_success"],
                         "successes_per_task": {t: r["tasks"][t]["successes"] for t in tasks},
                         "episodes_per_task": r["episodes_per_task"]})
    full = _success_cell(evals["full"], tasks) if "full" in evals else None
    methods: dict[str, dict[str, Any]] = {}
    for method in s["methods"]:
        for rho in s["rhos"]:
            rows = [r for r in runs if r["method"] == method and r["rho"] == rho]
            if not rows:
                continue
            cell: dict[str, Any] = {
                "curated_seeds": len(rows),
                "precision": _mean([r["precision"] for r in rows]),
                "recall": _mean([r["recall"] for r in rows]),
                "removed_fraction_by_defect": {
                    d: _mean([r["removed_fraction_by_defect"][d] for r in rows
                              if d in r["removed_fraction_by_defect"]])
                    for d in DEFECT_ORDER
                    if any(d in r["removed_fraction_by_defect"] for r in rows)},
                "kept_per_task": {t: _mean([r["kept_per_task"].get(t, 0) for r in rows])
                                  for t in tasks},
                "total_per_task": {t: _mean([r["total_per_task"].get(t, 0) for r in rows])
                                   for t in tasks},
                "min_kept_fraction": min(
                    r["kept_per_task"].get(t, 0) / r["total_per_task"][t]
                    for r in rows for t in tasks if r["total_per_task"].get(t)),
            }
            tag = _tag(method, rho)
            if tag in evals:
                cell["success"] = _success_cell(evals[tag], tasks)
            methods.setdefault(method, {})[f"{rho:g}"] = cell
    return {
        "runs": runs,
        "defect_counts": truth_counts,
        "full": full,
        "methods": methods,
        "targets": targets(methods, full),
    }


def _mean(values: list[float]) -> float:
    return sum(values) / len(values) if values else float("nan")


def targets(methods: dict[str, Any], full: dict[str, Any] | None) -> list[dict[str, Any]]:
    """Issue 7's targets, each with its figures and met / missed (None: not measured)."""
    out: list[dict[str, Any]] = []

    def success(method: str, rho: float) -> dict[str, Any] | None:
        return methods.get(method, {}).get(f"{rho:g}", {}).get("success")

    a5 = success("athena", 0.5)
    if a5 and full:
        out.append({"target": "ATHENA at rho=0.5 reaches full-data success (within its "
                              "95% interval)",
                    "figures": f"ATHENA {a5['mean']:.3f} [{a5['wilson95'][0]:.3f}, "
                               f"{a5['wilson95'][1]:.3f}] vs full {full['mean']:.3f}",
                    "met": a5["wilson95"][1] >= full["mean"]})
    for other in ("random", "oracle"):
        o5 = success(other, 0.5)
        if a5 and o5:
            out.append({"target": f"ATHENA beats {other.capitalize()} at rho=0.5",
                        "figures": f"{a5['mean']:.3f} vs {o5['mean']:.3f}",
                        "met": a5["mean"] > o5["mean"]})
    small = [(r, success("athena", r)) for r in (0.1, 0.25) if success("athena", r)]
    if small and full:
        out.append({"target": "ATHENA at rho=0.1 or 0.25 beats full data",
                    "figures": ", ".join(f"rho={r:g}: {c['mean']:.3f}" for r, c in small)
                               + f" vs full {full['mean']:.3f}",
                    "met": any(c["mean"] > full["mean"] for _, c in small)})
    if "athena" in methods and "global" in methods:
        a_min = min(c["min_kept_fraction"] for c in methods["athena"].values())
        g_min = min(c["min_kept_fraction"] for c in methods["global"].values())
        out.append({"target": "MII keeps every task represented where Global does not",
                    "figures": f"smallest kept fraction of a task over rho and seeds: "
                               f"ATHENA {a_min:.2f}, Global {g_min:.2f} (0 = a task dropped)",
                    "met": a_min > 0 and g_min == 0})
    return out


# --- report --------------------------------------------------------------------------------


def plots(p: dict[str, Any], stem: Path) -> list[str]:
    """Fig. 4-like success vs rho, Fig. 9-like demos kept per task, removal precision/recall."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s, methods, full = p["settings"], p["methods"], p["full"]
    stem.parent.mkdir(parents=True, exist_ok=True)
    paths = []
    rhos = s["rhos"]

    fig, ax = plt.subplots(figsize=(6, 4))
    for method, cells in methods.items():
        pts = [(float(r), c["success"]) for r, c in cells.items() if "success" in c]
        if not pts:
            continue
        xs = [x for x, _ in pts]
        ys = [100 * c["mean"] for _, c in pts]
        err = [[100 * (c["mean"] - c["wilson95"][0]) for _, c in pts],
               [100 * (c["wilson95"][1] - c["mean"]) for _, c in pts]]
        ax.errorbar(xs, ys, yerr=err, marker="o", capsize=3, label=method)
    if full:
        ax.axhline(100 * full["mean"], ls="--", c="k", label="full data")
        ax.axhspan(100 * full["wilson95"][0], 100 * full["wilson95"][1], color="k", alpha=0.08)
    ax.set_xlabel("filtering ratio rho (fraction removed)")
    ax.set_ylabel("mean success over tasks (%)")
    ax.set_xticks(rhos)
    ax.set_title("Curated subsets vs full data (95% Wilson, pooled)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    paths.append(str(stem) + "_success.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    tasks = s["tasks"]
    fig, axes = plt.subplots(1, len(rhos), figsize=(4.5 * len(rhos), 3.6), squeeze=False)
    width = 0.8 / max(1, len(methods))
    for ax, rho in zip(axes[0], rhos, strict=True):
        for k, (method, cells) in enumerate(methods.items()):
            c = cells.get(f"{rho:g}")
            if c is None:
                continue
            ax.bar([i + k * width for i in range(len(tasks))],
                   [c["kept_per_task"][t] for t in tasks], width, label=method)
        ax.set_xticks([i + 0.4 - width / 2 for i in range(len(tasks))], tasks, rotation=20,
                      fontsize=8)
        ax.set_title(f"demos kept per task, rho={rho:g}")
    axes[0][0].set_ylabel("demos kept (mean over seeds)")
    axes[0][-1].legend(fontsize=7)
    fig.tight_layout()
    paths.append(str(stem) + "_kept_per_task.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for method, cells in methods.items():
        xs = [float(r) for r in cells]
        axes[0].plot(xs, [c["precision"] for c in cells.values()], marker="o", label=method)
        axes[1].plot(xs, [c["recall"] for c in cells.values()], marker="o", label=method)
    counts = list(p["defect_counts"].values())
    total = sum(sum(c.values()) for c in counts)
    if total:  # what a random removal's precision is expected to be
        share = sum(c.get(d, 0) for c in counts for d in HARMFUL) / total
        axes[0].axhline(share, ls="--", c="gray", label="harmful share (random)")
    for ax, what in zip(axes, ("precision", "recall"), strict=True):
        ax.set_xlabel("rho")
        ax.set_ylabel(what)
        ax.set_ylim(0, 1)
        ax.set_xticks(rhos)
        ax.set_title(f"{what} of removing harmful demos ({', '.join(HARMFUL)})")
    axes[0].legend(fontsize=7)
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    paths.append(str(stem) + "_removal.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths


def _pct(cell: dict[str, Any] | None) -> str:
    if not cell:
        return "-"
    lo, hi = cell["wilson95"]
    text = f"{100 * cell['mean']:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]"
    if cell["seed_t95"]:
        t_lo, t_hi = cell["seed_t95"]
        text += f" ±{50 * (t_hi - t_lo):.1f}"
    return text


def _frac(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}"


def markdown(p: dict[str, Any]) -> str:
    s, methods, full = p["settings"], p["methods"], p["full"]
    rhos = [f"{r:g}" for r in s["rhos"]]
    done_seeds = full["seeds"] if full else 0
    success_rows = [["full data (rho=0)", *[_pct(full)] * len(rhos)]]
    success_rows += [[m, *[_pct(methods.get(m, {}).get(r, {}).get("success")) for r in rhos]]
                     for m in s["methods"]]
    kept_rows = []
    removal_rows = []
    for r in rhos:
        for m in s["methods"]:
            c = methods.get(m, {}).get(r)
            if c is None:
                continue
            kept_rows.append([f"{m} @ {r}", *[f"{c['kept_per_task'][t]:.1f} / "
                                              f"{c['total_per_task'][t]:.0f}"
                                              for t in s["tasks"]],
                              f"{c['min_kept_fraction']:.2f}"])
            removal_rows.append([f"{m} @ {r}", f"{c['precision']:.2f}", f"{c['recall']:.2f}",
                                 *[_frac(c["removed_fraction_by_defect"].get(d))
                                   for d in DEFECT_ORDER]])
    rollouts = [r for r in p["runs"] if r["method"] == "rollouts"]
    evaluated = sum(1 for r in p["runs"] if r["method"] != "rollouts" and "mean_success" in r)
    planned = len(s["seeds"]) * (1 + len(s["methods"]) * len(s["rhos"]))
    curated = sorted({r["seed"] for r in p["runs"] if r["method"] in METHODS})
    lines = [
        f"Command: `{p['command']}`  \nMachine: {p['machine']}  \nDate: {p['date']}  \n"
        f"Mode: {s['mode']}; wall time of this invocation {p['wall_seconds'] / 60:.1f} min; "
        f"policies evaluated: {evaluated} of {planned} (full-data: {done_seeds} of "
        f"{len(s['seeds'])} seeds); seeds curated: {curated or 'none yet'}"
        f"{'; failed jobs: ' + str(p['failed_jobs']) if p['failed_jobs'] else ''}.",
        "",
        f"Setup: tasks {', '.join(s['tasks'])}; {s['demos']} demos per task from the defect mix "
        f"`{s['mix']}` (dataset seed = repetition seed); policy preset `{s['preset']}`, "
        f"{s['steps']} steps, batch {s['batch_size']}, arm-state noise "
        f"{s.get('state_noise', 0.0)} rad, training seed = repetition seed, the "
        f"same for every subset; {s['rollouts']} labeled rollouts per task of the full-data "
        f"policy for ATHENA / Global (influence config `{s['influence']}`); every policy "
        f"evaluated on {s['eval_episodes']} episodes per task (seeds {EVAL_SEED}.."
        f"{EVAL_SEED + s['eval_episodes'] - 1}, the same for all); rho = fraction of demos "
        f"removed. Full-data rollout success used for curation: "
        + (", ".join(f"seed {r['seed']}: {100 * r['mean_success']:.0f}%" for r in rollouts)
           or "-") + ".",
        "",
        "Mean success over tasks, % (mean over seeds) [pooled 95% Wilson interval over all "
        "evaluation episodes] ±half-width of the 95% t-interval over seeds:",
        "",
        common.markdown_table(["method", *[f"rho={r}" for r in rhos]], success_rows),
        "",
        "Demos kept per task (mean over seeds) / total, and the smallest kept fraction of any "
        "task in any seed (0 = the task was dropped; Fig. 9):",
        "",
        common.markdown_table(["method @ rho", *s["tasks"], "min kept fraction"], kept_rows),
        "",
        f"Removal of the harmful demos ({', '.join(HARMFUL)}) against the simulator's ground "
        "truth: precision = harmful among removed, recall = removed among harmful; then the "
        "fraction of each defect's demos removed:",
        "",
        common.markdown_table(["method @ rho", "precision", "recall",
                               *[f"removed {d}" for d in DEFECT_ORDER]], removal_rows),
        "",
        "Targets:",
        "",
    ]
    lines += [f"- {t['target']}: {t['figures']}: {'met' if t['met'] else 'MISSED'}"
              for t in targets(methods, full)] or ["- not measured yet"]
    lines += ["", "Plots: " + ", ".join(f"`{x}`" for x in p["plots"]) + "; JSON: every "
              "per-seed run under `runs`."]
    return "\n".join(lines)
