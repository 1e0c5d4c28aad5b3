"""``athena-ros bench store``: the feature store's size under each on-disk form, and what the
smaller form does to the ranking, on a real curation of a simulated dataset.

One dataset (scripted demos with `make demo`'s defect mix, a policy trained on them, its
labeled rollouts; made once per ``--work``), then three curations, each into a fresh store:

- ``plain``: the features as ``featurize.dtype`` (float32), the reference;
- ``float16``: ``store.form: float16``, the same features stored in half the bytes;
- ``noise``: plain again with another ``featurize.seed``, i.e. another Monte-Carlo draw of the
  (tau, eps) noise: how much the method's own randomness moves the ranking.

The smaller form is within tolerance when it moves the ranking less than the noise draw does
(Spearman's rho and the overlap of the removed demos, both against the reference) and its
Spearman's rho is at least ``--min-spearman``. The table goes into RESULTS.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import shutil
import time
from pathlib import Path
from typing import Any

from . import common

logger = logging.getLogger(__name__)
HEADING = "Feature store: size and the float16 form (`bench store`)"
DEFAULT_OUT = "build/bench/store.json"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    common.add_common_arguments(parser, "store")
    parser.add_argument("--work", type=Path, default=None,
                        help="dataset, policy and stores, the dataset reused when present "
                        "(default build/bench/store_work[_quick])")
    parser.add_argument("--influence", type=Path, default=Path("config/influence.yaml"),
                        help="influence config the curations start from")
    parser.add_argument("--tasks", nargs="+", default=["lift_right", "lift_left"])
    parser.add_argument("--demos", type=int, default=50, help="demos per task")
    parser.add_argument("--rollouts", type=int, default=10, help="labeled rollouts per task")
    parser.add_argument("--mix", default="config/sim_tasks.yaml",
                        help="defect mix of the demos")
    parser.add_argument("--preset", default="small", help="policy preset")
    parser.add_argument("--steps", type=int, default=6000, help="policy training steps")
    parser.add_argument("--batch-size", type=int, default=128, help="policy training batch")
    parser.add_argument("--method", default="athena")
    parser.add_argument("--ratio", type=float, default=0.3, help="fraction of demos removed")
    parser.add_argument("--min-spearman", type=float, default=0.99,
                        help="the smaller form's Spearman's rho floor against the reference")


def _prepare(args: argparse.Namespace) -> tuple[Path, Path]:
    """The dataset (demos and rollouts) and the policy, made once per work directory."""
    from athena_ros.episodes import load_episodes
    from athena_ros.episodes.facts import KIND_DEMO
    from athena_ros.policy.config import PRESETS, PolicyConfig, TrainConfig
    from athena_ros.policy.evaluate import evaluate
    from athena_ros.policy.train import train_policy
    from athena_ros.sim.record import record_dataset

    data, ckpt, marker = args.work / "data", args.work / "policy", args.work / "prepared.json"
    settings = {k: getattr(args, k) for k in ("tasks", "demos", "rollouts", "mix", "preset",
                                              "steps", "batch_size")}
    if marker.exists() and json.loads(marker.read_text()).get("settings") == settings:
        return data, ckpt
    shutil.rmtree(args.work, ignore_errors=True)
    record_dataset(data, args.tasks, args.demos, args.mix, seed=0)
    demos, bad = load_episodes(data, kind=KIND_DEMO)
    if bad:
        raise RuntimeError(f"bench store: unreadable demos {[b.error for b in bad][:3]}")
    train_policy(demos, ckpt, PolicyConfig(**PRESETS[args.preset], tasks=tuple(args.tasks)),
                 TrainConfig(steps=args.steps, batch_size=args.batch_size, seed=0, threads=1),
                 progress=False)
    evaluate(ckpt, args.tasks, args.rollouts, workers=1, save_rollouts=data, progress=False)
    common.write_json(marker, {"demos": len(demos), "settings": settings})
    return data, ckpt


def _curate(args: argparse.Namespace, data: Path, ckpt: Path, name: str, form: str,
            seed: int) -> dict[str, Any]:
    """One curation into a fresh store: its scores, removed demos, store size and time."""
    from athena_ros.curation.job import curate
    from athena_ros.influence.config import InfluenceConfig
    from athena_ros.influence.store_budget import usage

    cfg = InfluenceConfig.from_yaml(args.influence)
    cfg = dataclasses.replace(
        cfg, store=dataclasses.replace(cfg.store, form=form),
        featurize=dataclasses.replace(cfg.featurize, seed=seed))
    cache, report = args.work / f"store_{name}", args.work / f"report_{name}"
    shutil.rmtree(cache, ignore_errors=True)
    t0 = time.monotonic()
    outcome = curate(data, args.method, args.ratio, ckpt, cfg, report=report, cache_dir=cache)
    return {"form": form, "featurize_seed": seed, "dtype": cfg.featurize.dtype,
            "store_bytes": usage(cache), "seconds": round(time.monotonic() - t0, 1),
            "scores": {d.episode_id: float(d.score) for d in outcome.demos},
            "removed": sorted(d.episode_id for d in outcome.demos if not d.kept)}


def compare(ref: dict[str, Any], other: dict[str, Any]) -> dict[str, float]:
    """Spearman's rho of the scores, the share of the reference's removed demos also removed,
    and the largest score change in units of the reference scores' standard deviation."""
    import numpy as np
    from scipy.stats import spearmanr

    ids = sorted(ref["scores"])
    a = np.array([ref["scores"][i] for i in ids])
    b = np.array([other["scores"][i] for i in ids])
    removed = set(ref["removed"])
    overlap = len(removed & set(other["removed"])) / len(removed) if removed else 1.0
    return {"spearman": float(spearmanr(a, b).statistic), "removed_overlap": overlap,
            "max_change_sd": float(np.max(np.abs(a - b)) / (np.std(a) or 1.0)),
            "same_removed": set(other["removed"]) == removed}


def render(payload: dict[str, Any]) -> str:
    runs, cmp_ = payload["runs"], payload["compare"]
    rows = []
    for name in sorted(runs, key=["plain", "float16", "noise"].index):  # the JSON sorts keys
        run, c = runs[name], cmp_.get(name)
        rows.append([f"`{name}`", run["form"], run["featurize_seed"],
                     f"{run['store_bytes'] / 1e6:.1f} MB", f"{run['seconds']:.0f} s",
                     "reference" if c is None else f"{c['spearman']:.5f}",
                     "" if c is None else f"{c['removed_overlap']:.3f}",
                     "" if c is None else f"{c['max_change_sd']:.2g}"])
    v = payload["verdict"]
    return "\n".join([
        f"`{payload['command']}` ({payload['machine']}, {payload['date']}): "
        f"{payload['demos']} demos ({payload['tasks']}, defect mix `{payload['mix']}`), "
        f"{payload['rollouts']} labeled rollouts ({payload.get('successes', '?')} successes), a "
        f"`{payload['preset']}` policy of {payload['steps']} steps (batch "
        f"{payload.get('batch_size', 64)}), `{payload['method']}` at ratio {payload['ratio']}; "
        "each run "
        "featurizes into a fresh store. Spearman's rho, the removed demos' overlap and the "
        "largest score change (in standard deviations of the reference scores) are against "
        "`plain`; `noise` is plain with another featurize.seed, the method's own randomness. "
        "MII's scores (Prop. 4.1) sum rank utilities, so a score moves only when the order of "
        "two influences flips: a change of 0 means that none did.",
        "",
        common.markdown_table(["run", "store.form", "featurize.seed", "store size", "time",
                               "Spearman", "removed overlap", "max change (sd)"], rows),
        "",
        f"float16 takes {v['size_ratio']:.3f} of the plain store's bytes; "
        + ("within tolerance: it moves the ranking less than the noise draw does and its "
           f"Spearman's rho is at least {payload['min_spearman']}."
           if v["within_tolerance"] else
           "**not** within tolerance (it moves the ranking more than the noise draw does, or "
           f"its Spearman's rho is below {payload['min_spearman']})."),
        "",
        "`config/influence.yaml` ships `store.form: float16` on this measurement (issue 36). The "
        "store's budget (`store.max_gb`, the recorder's `min_free_mb`, a kill mid-eviction) is "
        "tested by `tests/test_influence_store_budget.py`; `athena-ros cache du|prune` lists and "
        "removes keys.",
    ])


def _successes(data: Path) -> int:
    from athena_ros.episodes import load_episodes
    from athena_ros.episodes.facts import KIND_ROLLOUT

    return sum(bool(e.success) for e in load_episodes(data, kind=KIND_ROLLOUT)[0])


def run(args: argparse.Namespace) -> int:
    import torch

    torch.set_num_threads(1)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.quick:  # seconds: a smoke test of the benchmark, not a measurement
        args.demos, args.rollouts, args.preset, args.steps, args.batch_size = 3, 1, "tiny", 30, 32
    args.work = args.work or Path("build/bench/store_work" + ("_quick" if args.quick else ""))
    data, ckpt = _prepare(args)
    runs = {"plain": _curate(args, data, ckpt, "plain", "plain", 0),
            "float16": _curate(args, data, ckpt, "float16", "float16", 0),
            "noise": _curate(args, data, ckpt, "noise", "plain", 1)}
    cmp_ = {name: compare(runs["plain"], runs[name]) for name in ("float16", "noise")}
    f16, noise = cmp_["float16"], cmp_["noise"]
    verdict = {
        "size_ratio": runs["float16"]["store_bytes"] / runs["plain"]["store_bytes"],
        "within_tolerance": bool(
            f16["spearman"] >= max(noise["spearman"], args.min_spearman)
            and f16["removed_overlap"] >= noise["removed_overlap"]),
    }
    payload = {**common.header(common.command_line()), "runs": runs, "compare": cmp_,
               "verdict": verdict, "demos": len(runs["plain"]["scores"]),
               "tasks": ", ".join(args.tasks), "mix": Path(args.mix).name,
               "rollouts": args.rollouts * len(args.tasks), "successes": _successes(data),
               "preset": args.preset, "batch_size": args.batch_size,
               "steps": args.steps, "method": args.method, "ratio": args.ratio,
               "min_spearman": args.min_spearman}
    out = Path(args.out)
    common.write_json(out, payload)
    if args.results and not args.quick and out.resolve() == Path(DEFAULT_OUT).resolve():
        common.update_section(args.results, HEADING, render(payload))
    print(render(payload))
    print(json.dumps(verdict))
    return 0
