"""Signal study: how well each method's ranking finds the harmful demos, before retraining.

Per method and seed, from the curation scores and the simulator's ground truth (which the
curator never reads): the ROC-AUC of "harmful demos score lower" (1 = every harmful demo is
removed before any other, 0.5 = chance), the same AUC with episode length controlled --
(a) only pairs of demos of the same task and length stratum (length terciles within a task),
(b) after regressing length out of the scores within each task -- and, at each rho, the
precision of the removed set and Youden's J of the cut (the harmful demos' share removed minus
the benign demos' share removed; 0 for any rho at chance). Length control matters: a curation
benchmark must not be winnable by episode length (the Oracle baseline *is* length).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .quality_defs import HARMFUL, harmful_of, tag

STRATA = 3  # length strata per task


def auc(scores: np.ndarray, harmful: np.ndarray, pairs: np.ndarray | None = None) -> float | None:
    """P(score of a harmful demo < score of a benign one), ties counting 1/2, over the
    (harmful, benign) pairs allowed by the boolean matrix ``pairs`` (default all)."""
    s, h = np.asarray(scores, dtype=np.float64), np.asarray(harmful, dtype=bool)
    allowed = h[:, None] & ~h[None, :]
    if pairs is not None:
        allowed &= pairs
    if not allowed.any():
        return None
    wins = (s[:, None] < s[None, :]) + 0.5 * (s[:, None] == s[None, :])
    return float(wins[allowed].mean())


def strata(lengths: Sequence[float], tasks: Sequence[str], k: int = STRATA) -> np.ndarray:
    """Stratum label per demo: (task, length quantile bin among the task's demos)."""
    length, task = np.asarray(lengths, dtype=np.float64), np.asarray(tasks, dtype=object)
    out = np.empty(len(length), dtype=object)
    for t in set(task):
        idx = np.flatnonzero(task == t)
        ranks = np.argsort(np.argsort(length[idx], kind="stable"), kind="stable")
        for i, r in zip(idx, ranks, strict=True):
            out[i] = f"{t}:{min(k - 1, int(r * k / len(idx)))}"
    return out


def length_residuals(scores: Sequence[float], lengths: Sequence[float],
                     tasks: Sequence[str]) -> np.ndarray:
    """Scores minus their least-squares fit ``a_task + b_task * length`` within each task."""
    s, length = np.asarray(scores, dtype=np.float64), np.asarray(lengths, dtype=np.float64)
    task = np.asarray(tasks, dtype=object)
    out = np.empty_like(s)
    for t in set(task):
        idx = np.flatnonzero(task == t)
        x = np.stack([np.ones(len(idx)), length[idx]], axis=1)
        coef, *_ = np.linalg.lstsq(x, s[idx], rcond=None)
        out[idx] = s[idx] - x @ coef
    # rounding noise of an exact fit is no ranking signal
    out[np.abs(out) <= 1e-9 * max(1.0, float(np.abs(s).max(initial=0.0)))] = 0.0
    return out


def ranking_quality(scores: Sequence[float], defects: Sequence[str], lengths: Sequence[float],
                    tasks: Sequence[str], harmful: Sequence[str] = HARMFUL
                    ) -> dict[str, float | None]:
    """Raw, stratified and length-regressed AUC of one ranking (``harmful``: the defect names
    counted as harmful)."""
    s = np.asarray(scores, dtype=np.float64)
    h = np.isin(np.asarray(defects, dtype=object), list(harmful))
    st = strata(lengths, tasks)
    return {"auc": auc(s, h), "auc_strata": auc(s, h, st[:, None] == st[None, :]),
            "auc_resid": auc(length_residuals(s, lengths, tasks), h)}


def kind_quality(scores: Sequence[float], defects: Sequence[str], lengths: Sequence[float],
                 tasks: Sequence[str], harmful: Sequence[str]) -> dict[str, float | None]:
    """Per harmful kind, the AUC within length strata of that kind's demos against the benign
    ones (the other harmful kinds left out): which defects a ranking sees."""
    d = np.asarray(defects, dtype=object)
    benign = ~np.isin(d, list(harmful))
    out = {}
    for kind in harmful:
        keep = benign | (d == kind)
        out[kind] = ranking_quality(np.asarray(scores, dtype=np.float64)[keep], d[keep],
                                    np.asarray(lengths)[keep], np.asarray(tasks)[keep],
                                    (kind,))["auc_strata"]
    return out


def _seed_rows(seed_dir: Path, s: dict[str, Any]) -> dict[str, dict[str, Any]]:
    info_path = seed_dir / "demos.json"
    if not info_path.exists():
        return {}
    info = json.loads(info_path.read_text())
    harmful = harmful_of(s)
    rows: dict[str, dict[str, Any]] = {}
    for method in s["methods"]:
        outcomes = {rho: seed_dir / "curation" / f"{tag(method, rho)}.json" for rho in s["rhos"]}
        outcomes = {rho: json.loads(p.read_text()) for rho, p in outcomes.items() if p.exists()}
        if not outcomes:
            continue
        demos = next(iter(outcomes.values()))["demos"]  # scores do not depend on rho
        ids = [d["episode_id"] for d in demos]
        facts = ([d["score"] for d in demos], [info[i]["defect"] for i in ids],
                 [info[i]["length"] for i in ids], [info[i]["task"] for i in ids])
        row: dict[str, Any] = ranking_quality(*facts, harmful)
        if len(harmful) > 1:
            row.update({f"auc_strata/{k}": v for k, v in kind_quality(*facts, harmful).items()})
        n_harmful = sum(info[i]["defect"] in harmful for i in ids)
        for rho, out in outcomes.items():
            removed = [d["episode_id"] for d in out["demos"] if not d["kept"]]
            hit = sum(info[i]["defect"] in harmful for i in removed)
            row[f"precision_{rho:g}"] = hit / len(removed) if removed else None
            if 0 < n_harmful < len(ids):  # Youden's J of the cut: recall - benign removed
                row[f"youden_{rho:g}"] = (hit / n_harmful
                                          - (len(removed) - hit) / (len(ids) - n_harmful))
        rows[method] = row
    return rows


def study(work: Path, s: dict[str, Any]) -> dict[str, Any]:
    """Per method: the quality figures averaged over the seeds curated so far, and per seed."""
    per_seed = {str(seed): _seed_rows(work / f"seed{seed}", s) for seed in s["seeds"]}
    per_seed = {k: v for k, v in per_seed.items() if v}
    methods: dict[str, dict[str, Any]] = {}
    for method in s["methods"]:
        rows = [r[method] for r in per_seed.values() if method in r]
        if not rows:
            continue
        keys = sorted({k for r in rows for k in r})
        methods[method] = {k: _mean([r[k] for r in rows if r.get(k) is not None])
                           for k in keys}
        methods[method]["seeds"] = len(rows)
    harmful_share = None
    shares = []
    for seed in per_seed:
        info = json.loads((work / f"seed{seed}" / "demos.json").read_text())
        shares.append(sum(v["defect"] in harmful_of(s) for v in info.values())
                      / max(1, len(info)))
    if shares:
        harmful_share = sum(shares) / len(shares)
    return {"methods": methods, "per_seed": per_seed, "harmful_share": harmful_share}


def _mean(values: list[float]) -> float | None:
    return sum(values) / len(values) if values else None


def markdown(study_: dict[str, Any], rhos: Sequence[float]) -> str:
    """The signal-study table: one row per method."""
    from .common import markdown_table

    def f(x: float | None) -> str:
        return "-" if x is None else f"{x:.2f}"

    rows = [[m, str(c["seeds"]), f(c.get("auc")), f(c.get("auc_strata")), f(c.get("auc_resid")),
             *[f(c.get(f"precision_{r:g}")) for r in rhos]]
            for m, c in study_["methods"].items()]
    share = study_.get("harmful_share")
    return (markdown_table(["method", "seeds", "harmful ROC-AUC", "AUC within length strata",
                            "AUC, length regressed out",
                            *[f"precision @ rho={r:g}" for r in rhos]], rows)
            + ("" if share is None else
               f"\n\nChance: AUC 0.5; precision {share:.2f} (the harmful share of the demos)."))


def per_seed_markdown(study_: dict[str, Any], harmful: Sequence[str]) -> str:
    """Per method, the AUC within length strata on each seed (all harmful kinds, then each
    kind when there are several), and the worst seed."""
    from .common import markdown_table

    seeds = sorted(study_["per_seed"], key=int)
    if not seeds:
        return ""
    keys = ["auc_strata"] + ([f"auc_strata/{k}" for k in harmful] if len(harmful) > 1 else [])

    def cell(method: str, key: str) -> str:
        vals = [study_["per_seed"][seed].get(method, {}).get(key) for seed in seeds]
        shown = " / ".join("-" if v is None else f"{v:.2f}" for v in vals)
        known = [v for v in vals if v is not None]
        return f"{shown} (worst {min(known):.2f})" if len(known) > 1 else shown

    rows = [[m, *[cell(m, k) for k in keys]] for m in study_["methods"]]
    heads = ["all harmful"] + [f"{k} only" for k in harmful][: len(keys) - 1]
    return (f"Per seed ({' / '.join(seeds)}), AUC within length strata:\n\n"
            + markdown_table(["method", *heads], rows))
