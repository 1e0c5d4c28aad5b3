"""Aggregation of a ``bench quality`` work directory: success with pooled Wilson and seed
t-intervals, paired differences to ATHENA over seeds, removal precision / recall against the
simulator's ground truth, and the benchmark's targets met or missed."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from . import signal
from .quality_defs import HARMFUL, defect_order, harmful_of, tag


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


def _success_cell(evals: dict[int, dict[str, Any]], tasks: list[str]) -> dict[str, Any]:
    """Mean success over seeds (each seed: mean over tasks), pooled Wilson and seed intervals."""
    per_seed = [e["mean_success"] for e in evals.values()]
    k = sum(e["tasks"][t]["successes"] for e in evals.values() for t in tasks)
    n = sum(e["tasks"][t]["episodes"] for e in evals.values() for t in tasks)
    return {
        "seeds": len(evals), "mean": sum(per_seed) / len(per_seed), "per_seed": per_seed,
        "by_seed": {str(s): e["mean_success"] for s, e in evals.items()},
        "successes": k, "trials": n, "wilson95": wilson(k, n),
        "seed_t95": seed_interval(per_seed),
        "per_task": {t: sum(e["tasks"][t]["success_rate"] for e in evals.values()) / len(evals)
                     for t in tasks},
    }


def paired_difference(a: dict[str, float], b: dict[str, float]) -> dict[str, Any] | None:
    """``a - b`` over the seeds both have: mean and 95% t-interval of the paired differences."""
    seeds = sorted(set(a) & set(b))
    if not seeds:
        return None
    diffs = [a[s] - b[s] for s in seeds]
    return {"seeds": len(seeds), "mean": sum(diffs) / len(diffs), "t95": seed_interval(diffs)}


def removal_stats(outcome: dict[str, Any], truth: dict[str, str],
                  harmful_names: tuple[str, ...] = HARMFUL) -> dict[str, Any]:
    """Precision / recall of the removed set against the harmful demos (ground truth)."""
    removed = {d["episode_id"] for d in outcome["demos"] if not d["kept"]}
    harmful = {e for e, d in truth.items() if d in harmful_names}
    hit = len(removed & harmful)
    by_defect = {}
    for defect in defect_order(truth.values()):
        ids = {e for e, d in truth.items() if d == defect}
        if ids:
            by_defect[defect] = len(removed & ids) / len(ids)
    return {
        "removed": len(removed), "harmful": len(harmful), "removed_harmful": hit,
        "precision": hit / len(removed) if removed else 0.0,
        "recall": hit / len(harmful) if harmful else 0.0,
        "removed_fraction_by_defect": by_defect,
    }


def _read(path: Path) -> Any:
    return json.loads(path.read_text()) if path.exists() else None


def aggregate(work: Path, s: dict[str, Any]) -> dict[str, Any]:
    """Summaries over whatever seeds / subsets have finished in ``work``."""
    tasks = s["tasks"]
    runs: list[dict[str, Any]] = []
    evals: dict[str, dict[int, dict[str, Any]]] = {}
    truth_counts: dict[str, dict[str, int]] = {}
    for seed in s["seeds"]:
        seed_dir = work / f"seed{seed}"
        truth = _read(seed_dir / "truth.json") or {}
        for d in truth.values():
            truth_counts.setdefault(str(seed), {}).setdefault(d, 0)
            truth_counts[str(seed)][d] += 1
        e = _read(seed_dir / "eval" / "full.json")
        if e:
            evals.setdefault("full", {})[seed] = e
            runs.append({"seed": seed, "method": "full", "rho": 0.0,
                         "mean_success": e["mean_success"],
                         "train_seconds": e.get("train_seconds")})
        for method in s["methods"]:
            for rho in s["rhos"]:
                outcome = _read(seed_dir / "curation" / f"{tag(method, rho)}.json")
                if not outcome or not truth:
                    continue
                row: dict[str, Any] = {
                    "seed": seed, "method": method, "rho": rho,
                    "kept_per_task": {t: c["kept"] for t, c in outcome["tasks"].items()},
                    "total_per_task": {t: c["total"] for t, c in outcome["tasks"].items()},
                    "curation_seconds": outcome["seconds"],
                    **removal_stats(outcome, truth, harmful_of(s)),
                }
                e = _read(seed_dir / "eval" / f"{tag(method, rho)}.json")
                if e:
                    evals.setdefault(tag(method, rho), {})[seed] = e
                    row.update(mean_success=e["mean_success"],
                               success_per_task={t: e["tasks"][t]["success_rate"]
                                                 for t in tasks},
                               train_seconds=e.get("train_seconds"))
                runs.append(row)
        r = _read(seed_dir / "rollouts.json")
        if r:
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
                    for d in defect_order(k for r in rows
                                          for k in r["removed_fraction_by_defect"])},
                "kept_per_task": {t: _mean([r["kept_per_task"].get(t, 0) for r in rows])
                                  for t in tasks},
                "total_per_task": {t: _mean([r["total_per_task"].get(t, 0) for r in rows])
                                   for t in tasks},
                "min_kept_fraction": min(
                    r["kept_per_task"].get(t, 0) / r["total_per_task"][t]
                    for r in rows for t in tasks if r["total_per_task"].get(t)),
            }
            if tag(method, rho) in evals:
                cell["success"] = _success_cell(evals[tag(method, rho)], tasks)
            methods.setdefault(method, {})[f"{rho:g}"] = cell
    _add_paired(methods, full, s.get("method_rho"))
    rollouts = [r for r in runs if r["method"] == "rollouts"]
    study = signal.study(work, s)
    return {
        "runs": runs,
        "defect_counts": truth_counts,
        "full": full,
        "rollout_success": _mean([r["mean_success"] for r in rollouts]) if rollouts else None,
        "methods": methods,
        "signal": study,
        "targets": targets(methods, full, study, rollouts, s.get("method_rho")),
    }


def _add_paired(methods: dict[str, Any], full: dict[str, Any] | None,
                method_rho: dict[str, float] | None = None) -> None:
    """Per method and rho: the paired difference of its success to ATHENA's over seeds, at
    the same rho, or at ATHENA's pre-registered rho when there is one (``method_rho``)."""
    fixed = f"{method_rho['athena']:g}" if method_rho and "athena" in method_rho else None
    for cells in methods.values():
        for rho, cell in cells.items():
            a_cell = methods.get("athena", {}).get(fixed or rho, {})
            athena = a_cell.get("success")
            if "success" in cell and athena:
                cell["minus_athena"] = paired_difference(cell["success"]["by_seed"],
                                                         athena["by_seed"])
            if full and athena and cell is a_cell:
                cell["full_minus_athena"] = paired_difference(full["by_seed"],
                                                              athena["by_seed"])


def _mean(values: list[float]) -> float:
    return sum(values) / len(values) if values else float("nan")


def targets(methods: dict[str, Any], full: dict[str, Any] | None, study: dict[str, Any],
            rollouts: list[dict[str, Any]], method_rho: dict[str, float] | None = None
            ) -> list[dict[str, Any]]:
    """The benchmark's targets, each with its figures and met / missed (absent: not measured);
    success at each method's pre-registered rho (``method_rho``), else at rho = 0.5."""
    out: list[dict[str, Any]] = []

    def rho_of(method: str) -> float:
        return (method_rho or {}).get(method, 0.5)

    def success(method: str) -> dict[str, Any] | None:
        return methods.get(method, {}).get(f"{rho_of(method):g}", {}).get("success")

    at = f"rho={rho_of('athena'):g}"

    if rollouts:
        rates = [r["mean_success"] for r in rollouts]
        out.append({"target": "full-data policy success on its curation rollouts in [30%, 70%]",
                    "figures": ", ".join(f"seed {r['seed']}: {100 * r['mean_success']:.0f}%"
                                         for r in rollouts),
                    "met": all(0.3 <= x <= 0.7 for x in rates)})
    a5 = success("athena")
    if a5 and full:
        out.append(_five_points_over(a5, full, f"ATHENA at {at}", "full data", "full"))
    r5 = success("random")
    if a5 and r5:
        out.append(_five_points_over(a5, r5, f"ATHENA at {at}", "Random", "Random"))
    from athena_ros.curation.methods import names as method_names

    SCREENED = method_names("screened")[0]
    screened = success(SCREENED)
    if screened:  # the ranking `make demo` ships, by the same bars as ATHENA
        who = f"the screened ranking ({SCREENED}) at rho={rho_of(SCREENED):g}"
        if full:
            out.append(_five_points_over(screened, full, who, "full data", "full", SCREENED))
        if r5 and rho_of(SCREENED) == rho_of("random"):
            out.append(_five_points_over(screened, r5, who, "Random", "Random", SCREENED))
    others = [m for m in method_names() if m not in ("athena", "random", SCREENED)
              and success(m)]
    if a5 and others:
        where = "their pre-registered rho" if method_rho else "rho=0.5"
        out.append({"target": "ATHENA >= " + ", ".join(others) + f" at {where} (mean over "
                              "seeds)",
                    "figures": ", ".join(f"{m} {100 * success(m)['mean']:.1f}%" for m in others)
                               + f" vs ATHENA {100 * a5['mean']:.1f}%",
                    "met": all(a5["mean"] >= success(m)["mean"] for m in others)})
    out += _signal_targets(study)
    a_cell = methods.get("athena", {}).get("0.5")
    if a_cell:
        g_cell = methods.get("global", {}).get("0.5")
        out.append({"target": "MII keeps every task at >= 30% of its demos at rho=0.5",
                    "figures": f"smallest kept fraction: ATHENA {a_cell['min_kept_fraction']:.2f}"
                               + (f", Global {g_cell['min_kept_fraction']:.2f}"
                                  if g_cell else ""),
                    "met": a_cell["min_kept_fraction"] >= 0.3})
    return out


#: The harmful kind that looks clean (smooth actions at normal length, the wrong target): only
#: the rollouts can show it, so the offline scorers should stay blind to it.
CLEAN_LOOKING = "blind"


def _signal_targets(study: dict[str, Any]) -> list[dict[str, Any]]:
    """ATHENA's harmful-demo AUC within length strata: mean >= 0.80 and >= 0.65 on every seed;
    on the clean-looking kind >= 0.75 where each scorer without rollouts stays <= 0.60."""
    from athena_ros.curation.methods import names as method_names

    means = study.get("methods", {})
    athena = means.get("athena", {})
    if athena.get("auc_strata") is None:
        return []
    per_seed = [row["athena"]["auc_strata"] for row in study.get("per_seed", {}).values()
                if row.get("athena", {}).get("auc_strata") is not None]
    worst = min(per_seed, default=athena["auc_strata"])
    out = [{"target": "harmful-demo ROC-AUC of ATHENA with length controlled: mean >= 0.80 "
                      "and >= 0.65 on every seed",
            "figures": f"within length strata mean {athena['auc_strata']:.2f}, worst seed "
                       f"{worst:.2f}; length regressed out {athena['auc_resid']:.2f}, raw "
                       f"{athena['auc']:.2f}",
            "met": athena["auc_strata"] >= 0.80 and worst >= 0.65}]
    key = f"auc_strata/{CLEAN_LOOKING}"
    if athena.get(key) is not None:
        offline = {m: means[m][key] for m in method_names("offline")
                   if means.get(m, {}).get(key) is not None}
        out.append({"target": f"on the clean-looking kind ({CLEAN_LOOKING}) ATHENA's AUC >= 0.75, "
                              "each offline scorer's <= 0.60",
                    "figures": f"ATHENA {athena[key]:.2f}; " + ", ".join(
                        f"{m} {v:.2f}" for m, v in offline.items()),
                    "met": athena[key] >= 0.75 and all(v <= 0.60 for v in offline.values())})
    return out


def _five_points_over(a: dict[str, Any], b: dict[str, Any], who: str, other: str,
                      short: str, name: str = "ATHENA") -> dict[str, Any]:
    """The target "``a`` >= ``b`` + 5 points with the paired 95% interval of a - b above 0"."""
    d = paired_difference(a["by_seed"], b["by_seed"])
    ci = d["t95"] if d else None
    return {"target": f"{who} >= {other} + 5 points, paired 95% interval of {name} - {short} "
                      "excluding 0",
            "figures": f"{100 * a['mean']:.1f}% vs {100 * b['mean']:.1f}%, paired "
                       + (f"[{100 * ci[0]:+.1f}, {100 * ci[1]:+.1f}]" if ci else "-"),
            "met": a["mean"] >= b["mean"] + 0.05 and bool(ci) and ci[0] > 0}
