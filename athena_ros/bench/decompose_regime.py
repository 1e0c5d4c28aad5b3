"""The paper's regime in ``bench decompose`` (issue 34 item 5): a pool from a recipe and each
training either from scratch or fine-tuned from a pretrained base, side by side.

* ``--recipe config/sim_pool_multitask.yaml --demos N``: the recipe's tasks, defect mix and
  harmful kinds; N demos per task planned at each development seed (``plan_dataset``'s
  largest-remainder counts: N = 12 holds every kind of the recipe's mix);
* ``--init scratch base``: each start point runs under ``WORK/<label>/`` with the same
  settings, seeds and data; ``base`` is the ``--base-recipe``'s base (default
  ``config/pretrain.yaml``), found in or built into the cache by
  :func:`athena_ros.policy.base.resolve_init`;
* per seed, beyond the noise sources: the harmful AUC within length strata per defect kind of
  MII, Global and per-task (``local``, CUPID-style) scores, of the seed and checkpoint
  ensembles, and of the offline scorers on the same demos; the curation rollouts' success;
* :func:`side_by_side`: one table per figure, each start point in a column.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np

#: Demo-score methods of :func:`athena_ros.influence.mii.demo_scores` compared per kind.
KIND_METHODS = {"athena": "mii", "global": "global", "local": "local"}
#: The issue's pre-registered targets (RESULTS.md, "The paper's regime: pre-registered rules").
TARGETS = {"spearman_seed_min": 0.70, "auc_mean": 0.80, "auc_worst": 0.70, "blind": 0.75,
           "offline_blind_max": 0.60, "success": (0.30, 0.60)}


def recipe_settings(recipe: str, tasks: list[str] | None) -> dict[str, Any]:
    """Settings a pool recipe implies: its tasks (or the named subset), mix and harmful kinds."""
    from athena_ros.sim.recipes import load_recipe

    r = load_recipe(recipe)
    chosen = list(tasks) if tasks else r.tasks
    if unknown := [t for t in chosen if t not in r.tasks]:
        raise SystemExit(f"bench decompose: tasks {unknown} are not in {r.path}")
    if r.kind != "pool" or not r.harmful:
        raise SystemExit(f"bench decompose: {r.path} is not a pool recipe with harmful kinds")
    return {"recipe": str(recipe), "tasks": chosen, "mix": r.path, "harmful": list(r.harmful)}


def label(init: str) -> str:
    """The work sub-directory of a start point: scratch, base, or the path's last name."""
    return re.sub(r"[^A-Za-z0-9_.-]", "_", Path(init).stem if init.endswith(
        (".yaml", ".yml")) else Path(init).name) or "init"


def init_settings(s: dict[str, Any], init: str | None, base_recipe: str | None,
                  resolve: bool = True) -> dict[str, Any]:
    """The settings of one start point: ``init``, the checkpoint it names and its key, and its
    work directory (the study's own for a legacy run without ``--init``)."""
    if init is None:
        return {**s, "init": None, "init_path": None}
    from athena_ros.policy.request import BASE, SCRATCH

    out = {**s, "init": init, "work": str(Path(s["work"]) / label(init))}
    if init == SCRATCH:
        return {**out, "init_path": None}
    if not resolve:  # a report of what exists: the stored settings name the base
        return {**out, "init_path": "stored"}
    import logging

    from athena_ros.policy.base import resolve_init
    from athena_ros.policy.checkpoint import read_config

    what = base_recipe if init == BASE and base_recipe else init
    path = resolve_init(what, progress=False, say=logging.getLogger(__name__).warning)
    cfg = read_config(path)
    key = (cfg.get("base") or {}).get("id") or (cfg.get("lineage") or {}).get("base")
    return {**out, "init_path": str(path), "init_from": what, "base_key": key}


def _members(mats: dict[str, Any], s: dict[str, Any]) -> tuple[list[str], list[str]]:
    ckpts = ["full_d0"] + sorted(k for k in mats if k.startswith("step_"))[::-1]
    seeds = ["full_d0"] + sorted(k for k in mats if k.startswith("seed"))
    return ckpts, seeds


def seed_extras(seed_dir: Path, s: dict[str, Any]) -> dict[str, Any]:
    """Per-kind AUC within strata of each method and option, the offline scorers' on the same
    demos, and the curation rollouts' success, on one seed."""
    import json

    from athena_ros.influence.config import InfluenceConfig
    from athena_ros.influence.ensemble import ensemble_scores

    from .decompose_scores import _episodes
    from .decompose_stats import _load, rollout_set, scores

    harmful = tuple(s.get("harmful") or ("jitter",))
    mats = _load(seed_dir)
    demos, _ = _episodes(str(seed_dir / "data"))
    full = mats["full_d0"]
    by_id = {d.episode_id: d for d in demos}
    eps = [by_id[str(i)] for i in full["demo_ids"]]
    facts = ([e.ground_truth.get("defect") for e in eps], [e.length for e in eps],
             [e.task for e in eps])
    mii = InfluenceConfig.from_yaml(s["influence"]).mii
    a = rollout_set(full["rollout_ids"], s["rollouts"], "A")
    ckpts, seeds = _members(mats, s)
    out: dict[str, Any] = {"harmful": list(harmful), "kinds": {}, "offline": {}}
    for name, method in KIND_METHODS.items():
        def sc(key: str, name: str = name, method: str = method) -> np.ndarray:
            return _local(mats[key], a, mii) if method == "local" else scores(
                mats[key], a, name, mii)

        opts = {"current": sc("full_d0")}
        if len(seeds) > 1:
            opts["seed ensemble"] = ensemble_scores([sc(k) for k in seeds], facts[2])
        if len(ckpts) > 1:
            opts["checkpoint ensemble"] = ensemble_scores([sc(k) for k in ckpts], facts[2])
        out["kinds"][name] = {k: _kinds(v, facts, harmful) for k, v in opts.items()}
    from .offline_scorers import SCORERS

    acts = [e.actions for e in eps]
    for name, fn in SCORERS.items():
        out["offline"][name] = _kinds(fn(acts, facts[2]), facts, harmful)
    rollouts = json.loads((seed_dir / "rollouts.json").read_text())
    out["rollout_success"] = rollouts.get("mean_success")
    out["rollout_success_per_task"] = {t: v["success_rate"]
                                       for t, v in rollouts.get("tasks", {}).items()}
    out["demos"] = len(eps)
    out["harmful_share"] = float(np.mean([d in harmful for d in facts[0]]))
    return out


def _local(entry: dict[str, Any], rows: np.ndarray, mii: Any) -> np.ndarray:
    import dataclasses

    from athena_ros.influence.mii import demo_scores

    cfg = dataclasses.replace(mii, method="local")
    return demo_scores(entry["s"][rows], entry["returns"][rows].astype(np.float64),
                       entry["lengths"], list(entry["demo_tasks"]),
                       list(entry["rollout_tasks"][rows]), cfg).score


def _kinds(x: np.ndarray, facts: tuple[list, list, list], harmful: tuple[str, ...]
           ) -> dict[str, float | None]:
    from .signal import kind_quality, ranking_quality

    return {"all": ranking_quality(x, *facts, harmful)["auc_strata"],
            **kind_quality(x, *facts, harmful)}


def _f(x: Any) -> str:
    return "-" if x is None else f"{x:.2f}"


def _row(values: list[float | None]) -> str:
    got = [v for v in values if v is not None]
    if not got:
        return "-"
    return (f"{np.mean(got):.2f} (worst {min(got):.2f}; " + " / ".join(_f(v) for v in values)
            + ")")


def side_by_side(payloads: dict[str, dict[str, Any]]) -> tuple[dict[str, Any], str]:
    """The start points' figures per seed, mean and worst, as a dict and a markdown text."""
    from .common import markdown_table

    labels = list(payloads)
    seeds = sorted({int(k) for p in payloads.values() for k in p["per_seed"]})

    def per_seed(lab: str, get) -> list[float | None]:
        rows = payloads[lab]["per_seed"]
        out = []
        for k in seeds:
            r = rows.get(k, rows.get(str(k)))
            try:
                out.append(None if r is None else get(r))
            except (KeyError, TypeError):
                out.append(None)
        return out

    figures = {
        "Spearman, two training seeds (ATHENA)":
            lambda r: r["sources"]["athena"]["training seed"]["spearman"],
        "Spearman, two training seeds (Global)":
            lambda r: r["sources"]["global"]["training seed"]["spearman"],
        "Spearman, checkpoints (ATHENA)":
            lambda r: r["sources"]["athena"]["checkpoint"]["spearman"],
        "Spearman, two rollout sets (ATHENA)":
            lambda r: r["sources"]["athena"]["rollouts (two disjoint sets)"]["spearman"],
        "curation rollouts' success": lambda r: r["regime"]["rollout_success"],
    }
    harmful = next((r["regime"]["harmful"] for p in payloads.values()
                    for r in p["per_seed"].values() if "regime" in r), ["jitter"])
    for kind in ["all", *harmful]:
        for method in KIND_METHODS:
            for opt in ("current", "seed ensemble"):
                figures[f"AUC {kind}: {method}, {opt}"] = (
                    lambda r, k=kind, m=method, o=opt: r["regime"]["kinds"][m][o][k])
        for scorer in ("jerk", "sparc", "outlier"):
            figures[f"AUC {kind}: offline {scorer}"] = (
                lambda r, k=kind, sc=scorer: r["regime"]["offline"][sc][k])
    data = {name: {lab: per_seed(lab, get) for lab in labels} for name, get in figures.items()}
    rows = [[name, *[_row(data[name][lab]) for lab in labels]] for name in data
            if any(v is not None for lab in labels for v in data[name][lab])]
    text = markdown_table(["figure: mean (worst; per seed)", *labels], rows)
    text += (f"\n\nSeeds {' / '.join(map(str, seeds))}. AUC: harmful demos (each kind against "
             "the benign demos, the other harmful kinds left out; 'all': every harmful kind) "
             "within task x length-tercile strata; 'current': one policy, set-A rollouts, M "
             "draws; 'seed ensemble': the training seeds' scores standardized within the task "
             "and averaged; 'local': each demo scored on its own task's rollouts only.")
    return data, text
