"""Statistics of ``bench decompose``: per noise source, the Spearman correlation of the demo
scores between members and the spread of their harmful-demo AUC (length controlled: pairs
within the same task and length tercile, ``bench.signal``); then the AUC of each
noise-removing option per seed, and the tables."""

from __future__ import annotations

import itertools
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

METHODS = {"athena": "mii", "global": "global"}


def union_names(draw_sets: Sequence[int]) -> list[str]:
    """Unions of draw sets scored: the first two, the next two (disjoint from them) and all."""
    sets = [str(k) for k in draw_sets]
    out = []
    if len(sets) >= 2:
        out.append("".join(sets[:2]))
    if len(sets) >= 4:
        out.append("".join(sets[2:4]))
    if len(sets) >= 3:
        out.append("".join(sets))
    return out


def _load(seed_dir: Path) -> dict[str, dict[str, Any]]:
    out = {}
    for path in sorted((seed_dir / "S").glob("*.npz")):
        with np.load(path) as z:
            out[path.stem] = {k: z[k] for k in z.files}
        out[path.stem]["meta"] = json.loads(str(out[path.stem]["meta"]))
    return out


def rollout_set(ids: Sequence[str], per_set: int, which: str) -> np.ndarray:
    """Row mask of the curation rollouts ``rollout-<task>-<index>``: 'A' the first
    ``per_set`` of each task (bench quality's), 'B' the next ``per_set``, 'AB' both."""
    index = np.array([int(str(i).rsplit("-", 1)[1]) for i in ids])
    lo, hi = {"A": (0, per_set), "B": (per_set, 2 * per_set), "AB": (0, 2 * per_set)}[which]
    return (index >= lo) & (index < hi)


def scores(entry: dict[str, Any], rows: np.ndarray, method: str, mii: Any) -> np.ndarray:
    """Demo scores of ``method`` from the rows ``rows`` (mask or indices) of S."""
    import dataclasses

    from athena_ros.influence.mii import demo_scores

    cfg = dataclasses.replace(mii, method=METHODS[method])
    return demo_scores(entry["s"][rows], entry["returns"][rows].astype(np.float64),
                       entry["lengths"], list(entry["demo_tasks"]),
                       list(entry["rollout_tasks"][rows]), cfg).score


def bootstrap_rows(tasks: np.ndarray, base: np.ndarray, seed: int, b: int) -> np.ndarray:
    """Indices of one resample: each task's rollouts in ``base`` drawn with replacement."""
    rng = np.random.default_rng([seed, b])
    idx = [rng.choice(np.flatnonzero(base & (tasks == t)), int((base & (tasks == t)).sum()))
           for t in sorted(set(tasks[base]))]
    return np.concatenate(idx)


def _summary(members: list[np.ndarray], quality) -> dict[str, Any]:
    from scipy.stats import spearmanr

    rhos = [float(spearmanr(a, b).statistic) for a, b in itertools.combinations(members, 2)]
    aucs = [quality(m)["auc_strata"] for m in members]
    return {"members": len(members), "spearman": float(np.mean(rhos)) if rhos else None,
            "spearman_pairs": rhos, "auc": aucs, "auc_mean": float(np.mean(aucs)),
            "auc_range": float(max(aucs) - min(aucs)), "auc_std": float(np.std(aucs))}


def seed_study(seed_dir: Path, s: dict[str, Any], seed: int) -> dict[str, Any]:
    """Every source's summary and every option's ranking quality on one seed."""
    from athena_ros.influence.config import InfluenceConfig
    from athena_ros.influence.ensemble import ensemble_scores

    from .decompose_scores import _episodes
    from .signal import ranking_quality

    mats = _load(seed_dir)
    demos, _ = _episodes(str(seed_dir / "data"))
    full = mats["full_d0"]
    by_id = {d.episode_id: d for d in demos}
    ids = [str(i) for i in full["demo_ids"]]
    tasks = list(full["demo_tasks"])
    defects = [by_id[i].ground_truth.get("defect") for i in ids]
    lengths = [by_id[i].length for i in ids]
    for name, m in mats.items():
        if [str(i) for i in m["demo_ids"]] != ids or list(m["rollout_ids"]) != list(
                full["rollout_ids"]):
            raise RuntimeError(f"{seed_dir}/S/{name}: other episodes than full_d0")
    mii = InfluenceConfig.from_yaml(s["influence"]).mii
    rid, rtasks = full["rollout_ids"], full["rollout_tasks"]
    a, b, ab = (rollout_set(rid, s["rollouts"], w) for w in ("A", "B", "AB"))

    harmful = {"harmful": tuple(s["harmful"])} if s.get("harmful") else {}  # a recipe's

    def quality(x: np.ndarray) -> dict[str, Any]:
        return ranking_quality(x, defects, lengths, tasks, **harmful)

    draws = [k for k in mats if k.startswith("full_d") and len(k) == len("full_d0")]
    ckpts = ["full_d0"] + sorted(k for k in mats if k.startswith("step_"))[::-1]
    seeds_ = ["full_d0"] + sorted(k for k in mats if k.startswith("seed"))
    unions = union_names(range(len(draws)))
    out: dict[str, Any] = {"sources": {}, "options": {}, "costs": costs(mats, seed_dir)}
    for method in METHODS:
        def sc(name: str, rows: np.ndarray, method: str = method) -> np.ndarray:
            return scores(mats[name], rows, method, mii)

        src = {
            f"draws (M={s['draws']})": _summary([sc(k, a) for k in draws], quality),
            "rollouts (two disjoint sets)": _summary([sc("full_d0", a), sc("full_d0", b)],
                                                      quality),
            "rollouts (bootstrap)": _summary(
                [sc("full_d0", bootstrap_rows(rtasks, a, seed, k)) for k in range(s["bootstrap"])],
                quality),
            "training seed": _summary([sc(k, a) for k in seeds_], quality),
            "checkpoint": _summary([sc(k, a) for k in ckpts], quality),
        }
        if len(unions) >= 2:
            src[f"draws (M={2 * s['draws']})"] = _summary(
                [sc(f"full_d{u}", a) for u in unions[:2]], quality)
        out["sources"][method] = src
        opts = {f"current (M={s['draws']}, {s['rollouts']} rollouts, 1 checkpoint)":
                sc("full_d0", a),
                f"{2 * s['rollouts']} rollouts per task": sc("full_d0", ab),
                f"checkpoint ensemble K={len(ckpts)}": ensemble_scores(
                    [sc(k, a) for k in ckpts], tasks),
                f"checkpoint ensemble K={len(ckpts)}, {2 * s['rollouts']} rollouts":
                    ensemble_scores([sc(k, ab) for k in ckpts], tasks)}
        if len(seeds_) > 1:
            opts[f"seed ensemble ({len(seeds_)} policies)"] = ensemble_scores(
                [sc(k, a) for k in seeds_], tasks)
        for u in dict.fromkeys([unions[0], unions[-1]] if unions else []):  # 2M and D*M
            m = s["draws"] * len(u)
            opts[f"M={m} draws"] = sc(f"full_d{u}", a)
            opts[f"M={m} draws, {2 * s['rollouts']} rollouts"] = sc(f"full_d{u}", ab)
        out["options"][method] = {k: quality(v) for k, v in opts.items()}
    return out


def costs(mats: dict[str, dict[str, Any]], seed_dir: Path) -> dict[str, Any]:
    """Featurization wall seconds of one (model, draw set) and its samples."""
    base = mats["full_d0"]["meta"]
    prep = json.loads((seed_dir / "rollouts.json").read_text())
    return {"featurize_seconds": base.get("seconds", {}).get("featurize"),
            "featurize_cpu_seconds": base.get("cpu"),
            "hessian_and_scores_seconds": base.get("seconds", {}).get("hessian_and_scores"),
            "samples": base.get("samples"), "rollout_seconds_all_sets": prep.get("seconds"),
            "rollout_success": prep.get("mean_success")}


def aggregate(per_seed: dict[int, dict[str, Any]]) -> dict[str, Any]:
    """Mean over seeds of each source's figures, mean and worst-seed AUC of each option."""
    if not per_seed:
        return {"sources": {}, "options": {}}
    seeds = list(per_seed.values())
    sources: dict[str, Any] = {}
    options: dict[str, Any] = {}
    for method in METHODS:
        for name in dict.fromkeys(n for r in seeds for n in r["sources"][method]):
            rows = [r["sources"][method][name] for r in seeds if name in r["sources"][method]]
            sources.setdefault(method, {})[name] = {
                k: float(np.mean([r[k] for r in rows if r[k] is not None]))
                for k in ("spearman", "auc_range", "auc_std") if any(r[k] is not None
                                                                     for r in rows)}
            sources[method][name]["members"] = max(r["members"] for r in rows)
        names = dict.fromkeys(n for r in seeds for n in r["options"][method])
        for name in names:
            aucs = [r["options"][method][name]["auc_strata"] for r in seeds
                    if name in r["options"][method]]
            options.setdefault(method, {})[name] = {
                "per_seed": aucs, "mean": float(np.mean(aucs)), "worst": float(min(aucs)),
                "seeds": len(aucs)}
    return {"sources": sources, "options": options}


def markdown(payload: dict[str, Any]) -> str:
    from .common import markdown_table

    def f(x: Any) -> str:
        return "-" if x is None else f"{x:.2f}"

    per_seed = payload["per_seed"]
    seeds = sorted(per_seed, key=int)

    def each(method: str, name: str, key: str) -> str:
        vals = [per_seed[k]["sources"][method].get(name, {}).get(key) for k in seeds]
        return " / ".join(f(v) for v in vals)

    rows = []
    for name, row in payload["sources"].get("athena", {}).items():
        g = payload["sources"]["global"][name]
        rows.append([name, str(row["members"]),
                     f"{f(row.get('spearman'))} ({each('athena', name, 'spearman')})",
                     f"{f(g.get('spearman'))} ({each('global', name, 'spearman')})",
                     f"{f(row.get('auc_range'))} ({each('athena', name, 'auc_range')})",
                     f"{f(row.get('auc_std'))} ({each('athena', name, 'auc_std')})",
                     f"{f(g.get('auc_range'))} ({each('global', name, 'auc_range')})"])
    text = markdown_table(
        ["noise source", "members", "Spearman ATHENA: mean (per seed)", "Spearman Global",
         "AUC range ATHENA: mean (per seed)", "AUC std ATHENA", "AUC range Global"], rows)
    text += (f"\n\nSeeds {' / '.join(map(str, seeds))}; Spearman: mean over the pairs of "
             "members; AUC range: largest minus smallest member's harmful-demo AUC within "
             "length strata; '-': a single member on that seed.")
    rows = []
    options = payload["options"].get("athena", {})
    for name, row in sorted(options.items(), key=lambda kv: not kv[0].startswith("current")):
        g = payload["options"]["global"][name]
        rows.append([name, " / ".join(map(f, row["per_seed"])), f(row["mean"]), f(row["worst"]),
                     " / ".join(map(f, g["per_seed"])), f(g["mean"]), f(g["worst"])])
    text += "\n\n" + markdown_table(
        ["option", "ATHENA AUC per seed", "mean", "worst", "Global AUC per seed", "mean",
         "worst"], rows)
    cost_rows = [[str(k), f"{per_seed[k]['costs']['samples']}",
                  f"{per_seed[k]['costs']['featurize_cpu_seconds']:.0f}",
                  f"{per_seed[k]['costs']['rollout_seconds_all_sets']:.0f}",
                  f"{100 * per_seed[k]['costs']['rollout_success']:.0f}%"] for k in seeds]
    text += "\n\n" + markdown_table(
        ["seed", "samples featurized (demos + all rollouts)", "featurize + score CPU s (one model, "
         "one draw set)", "rollouts s (both sets)", "rollout success"], cost_rows)
    costs = payload.get("draw_costs")
    if costs:
        ms = sorted((k for k in costs if k.startswith("M=")), key=lambda k: int(k[2:]))
        text += "\n\n" + markdown_table(
            ["draws per sample (one pass)", *ms],
            [["CPU s per 1000 samples", *[f"{costs[k]:.1f}" for k in ms]],
             ["relative to M=4", *[f"{costs[k] / costs['M=4']:.2f}x" for k in ms]]])
    return text
