"""Smoke test: tiny configurations of ``bench quality`` and ``bench speed`` write well-formed
JSON (keys, shapes, rates and precision / recall in [0, 1], per-task counts that add up) and
their RESULTS.md sections."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import scipy.stats

from athena_ros.bench import quality, quality_stats
from athena_ros.cli import main
from athena_ros.curation.job import CurationOutcome, curate
from athena_ros.influence.config import InfluenceConfig
from athena_ros.policy.evaluate import wilson_interval


def first_config(tmp_path: Path) -> InfluenceConfig:
    """The influence config the benchmark curated with (its feature store, seed 0)."""
    cfg = InfluenceConfig.from_yaml("config/influence.yaml")
    return dataclasses.replace(
        cfg, store=dataclasses.replace(cfg.store, root=str(tmp_path / "q" / "seed0" / "features")))


def _rate(x: float) -> bool:
    return 0.0 <= x <= 1.0


HARMFUL = {"jitter"}  # the defects the benchmark calls harmful (quality_defs)


def expected_targets(methods: dict, full: dict | None, study: dict,
                     rollouts: list[dict]) -> dict[str, bool]:
    """The benchmark's verdicts, recomputed from the cells (target text prefix -> met)."""
    def cell(m: str) -> dict | None:
        return methods.get(m, {}).get("0.5", {}).get("success")

    out = {}
    if rollouts:
        out["full-data policy success"] = all(0.3 <= r["mean_success"] <= 0.7 for r in rollouts)
    a5, r5 = cell("athena"), cell("random")

    def paired_low(other: dict, a: dict | None = None) -> float | None:
        a = a or a5
        diffs = [a["by_seed"][s] - other["by_seed"][s] for s in sorted(a["by_seed"])
                 if s in other["by_seed"]]
        if len(diffs) < 2:
            return None
        half = scipy.stats.t.ppf(0.975, len(diffs) - 1) * np.std(diffs, ddof=1)
        return np.mean(diffs) - half / np.sqrt(len(diffs))

    if a5 and full:
        low = paired_low(full)
        out["ATHENA at rho=0.5 >= full"] = (a5["mean"] >= full["mean"] + 0.05
                                            and low is not None and low > 0)
    if a5 and r5:
        low = paired_low(r5)
        out["ATHENA at rho=0.5 >= Random"] = (a5["mean"] >= r5["mean"] + 0.05
                                              and low is not None and low > 0)
    s5 = cell("athena_outlier")
    for other, name in ((full, "full"), (r5, "Random")):
        if s5 and other:
            low = paired_low(other, s5)
            out[f"{SCREENED_AT} >= {name}"] = (s5["mean"] >= other["mean"] + 0.05
                                              and low is not None and low > 0)
    others = [m for m in ("global", "demo_score", "cupid", "oracle", "tss", "distillation",
                          "jerk", "sparc", "outlier", "self_influence") if cell(m)]
    if a5 and others:
        out["ATHENA >= "] = all(a5["mean"] >= cell(m)["mean"] for m in others)
    auc = study.get("methods", {}).get("athena", {}).get("auc_strata")
    if auc is not None:
        seeds = [r["athena"]["auc_strata"] for r in study.get("per_seed", {}).values()
                 if "athena" in r]
        out["harmful-demo ROC-AUC"] = auc >= 0.80 and min(seeds, default=auc) >= 0.65
    if methods.get("athena", {}).get("0.5"):
        out["MII keeps every task"] = methods["athena"]["0.5"]["min_kept_fraction"] >= 0.3
    return out


SCREENED_AT = "the screened ranking (athena_outlier) at rho=0.5"
PREFIXES = ("full-data policy success", "ATHENA at rho=0.5 >= full",
            "ATHENA at rho=0.5 >= Random", "ATHENA >= ", "harmful-demo ROC-AUC",
            "MII keeps every task")
ALL_PREFIXES = (*PREFIXES, "on the clean-looking kind", f"{SCREENED_AT} >= full",
                f"{SCREENED_AT} >= Random")


def verdicts(targets: list[dict]) -> dict[str, bool]:
    found = {prefix: t["met"] for t in targets for prefix in ALL_PREFIXES
             if t["target"].startswith(prefix)}
    assert len(found) == len(targets), [t["target"] for t in targets]
    return found


def check_against_the_runs(q: dict, work: Path) -> None:
    """Precision, recall, success cells and target verdicts recomputed from what the run
    stored: each seed's curation outcomes, ground truth and evaluations."""
    s = q["settings"]
    for method, cells in q["methods"].items():
        for rho_key, cell in cells.items():
            rows = []
            for seed in s["seeds"]:
                seed_dir = work / f"seed{seed}"
                truth = json.loads((seed_dir / "truth.json").read_text())
                outcome = json.loads((seed_dir / "curation" / f"{method}_{rho_key}.json")
                                     .read_text())
                removed = {d["episode_id"] for d in outcome["demos"] if not d["kept"]}
                harmful = {e for e, d in truth.items() if d in HARMFUL}
                hit = len(removed & harmful)
                rows.append((hit / len(removed) if removed else 0.0,
                             hit / len(harmful) if harmful else 0.0))
                (run,) = [r for r in q["runs"] if r["seed"] == seed and r["method"] == method
                          and f"{r['rho']:g}" == rho_key]
                assert (run["removed"], run["harmful"], run["removed_harmful"]) == (
                    len(removed), len(harmful), hit)
                assert (run["precision"], run["recall"]) == pytest.approx(rows[-1])
                ev = json.loads((seed_dir / "eval" / f"{method}_{rho_key}.json").read_text())
                assert run["mean_success"] == ev["mean_success"]
            assert cell["precision"] == pytest.approx(sum(r[0] for r in rows) / len(rows))
            assert cell["recall"] == pytest.approx(sum(r[1] for r in rows) / len(rows))
            evals = [json.loads((work / f"seed{seed}" / "eval" / f"{method}_{rho_key}.json")
                                .read_text()) for seed in s["seeds"]]
            k = sum(e["tasks"][t]["successes"] for e in evals for t in s["tasks"])
            n = sum(e["tasks"][t]["episodes"] for e in evals for t in s["tasks"])
            assert (cell["success"]["successes"], cell["success"]["trials"]) == (k, n)
            assert cell["success"]["wilson95"] == pytest.approx(list(wilson_interval(k, n)))
            assert cell["success"]["mean"] == pytest.approx(
                sum(e["mean_success"] for e in evals) / len(evals))
    rollouts = [json.loads((work / f"seed{seed}" / "rollouts.json").read_text())
                for seed in s["seeds"]]
    assert [r["mean_success"] for r in q["runs"] if r["method"] == "rollouts"] == [
        r["mean_success"] for r in rollouts]
    assert verdicts(q["targets"]) == expected_targets(q["methods"], q["full"], q["signal"],
                                                      rollouts)


def _cell(by_seed: list[float], min_kept: float = 0.5) -> dict:
    return {"success": {"mean": float(np.mean(by_seed)),
                        "by_seed": {str(s): v for s, v in enumerate(by_seed)}},
            "min_kept_fraction": min_kept}


def _scenario(athena: list[float], random: list[float], oracle: float, rollouts: list[float],
              auc: float, min_kept: float) -> tuple:
    methods = {"athena": {"0.5": _cell(athena, min_kept)}, "random": {"0.5": _cell(random)},
               "oracle": {"0.5": _cell([oracle] * 3)}, "global": {"0.5": _cell([0.1] * 3)}}
    study = {"methods": {"athena": {"auc_strata": auc, "auc_resid": auc, "auc": auc}}}
    runs = [{"seed": s, "mean_success": x} for s, x in enumerate(rollouts)]
    full = {"mean": 0.3, "by_seed": {"0": 0.3, "1": 0.31, "2": 0.29}}
    return methods, full, study, runs


def test_target_verdicts_by_hand() -> None:
    """Each verdict of the quality targets on cells that decide it by a clear margin, both
    ways (a tie with a baseline counts as >=; the Random target also needs its paired
    interval above 0)."""
    met = _scenario([0.5, 0.5, 0.5], [0.3, 0.31, 0.29], 0.5, [0.4, 0.6], 0.8, 0.3)
    got = verdicts(quality_stats.targets(*met))
    assert got == dict.fromkeys(PREFIXES, True)
    missed = _scenario([0.34, 0.34, 0.34], [0.3, 0.3, 0.3], 0.36, [0.2, 0.6], 0.74, 0.29)
    got = verdicts(quality_stats.targets(*missed))
    assert got == dict.fromkeys(PREFIXES, False)
    noisy = _scenario([0.6, 0.4, 0.5], [0.3, 0.5, 0.2], 0.5, [0.4, 0.6], 0.8, 0.3)
    assert np.mean([0.6, 0.4, 0.5]) >= np.mean([0.3, 0.5, 0.2]) + 0.05  # mean alone would pass
    assert not verdicts(quality_stats.targets(*noisy))["ATHENA at rho=0.5 >= Random"]
    for scenario in (met, missed, noisy):
        assert verdicts(quality_stats.targets(*scenario)) == expected_targets(*scenario)


def _signal_verdicts(seed_aucs: list[float], blind: dict[str, float]) -> dict[str, bool]:
    """The two signal targets on a study with per-seed AUCs and per-method `blind` AUCs."""
    per_seed = {str(k): {"athena": {"auc_strata": v}} for k, v in enumerate(seed_aucs)}
    mean = float(np.mean(seed_aucs))
    methods = {m: {"auc_strata/blind": v} for m, v in blind.items()}
    methods["athena"].update(auc_strata=mean, auc_resid=mean, auc=mean)
    return verdicts(quality_stats.targets({}, None, {"methods": methods, "per_seed": per_seed},
                                          []))


def test_signal_targets_by_hand() -> None:
    """AUC: a mean >= 0.80 is not enough when one seed is below 0.65; the clean-looking kind
    needs ATHENA >= 0.75 and every offline scorer <= 0.60 (those not run are not judged)."""
    blind_ok = {"athena": 0.8, "jerk": 0.4, "sparc": 0.5, "outlier": 0.1,
                "self_influence": 0.6}
    assert _signal_verdicts([0.86, 0.82, 0.75], blind_ok) == {
        "harmful-demo ROC-AUC": True, "on the clean-looking kind": True}
    assert _signal_verdicts([0.95, 0.9, 0.62], {**blind_ok, "self_influence": 0.61}) == {
        "harmful-demo ROC-AUC": False, "on the clean-looking kind": False}
    assert _signal_verdicts([0.78, 0.79, 0.8], {"athena": 0.74, "jerk": 0.3}) == {
        "harmful-demo ROC-AUC": False, "on the clean-looking kind": False}
    assert _signal_verdicts([0.8, 0.8], {"athena": 0.75, "outlier": 0.6})[
        "on the clean-looking kind"]


def test_targets_at_pre_registered_ratios() -> None:
    """With a pre-registration each method is judged at its own rho: ATHENA and Random at
    0.3, Global at 0.1; cells at other ratios are not looked at."""
    methods, full, study, runs = _scenario([0.34] * 3, [0.3] * 3, 0.3, [0.4, 0.6], 0.8, 0.3)
    methods["athena"]["0.3"] = _cell([0.5, 0.52, 0.48])
    methods["random"]["0.3"] = _cell([0.3, 0.31, 0.29])
    methods["global"]["0.1"] = _cell([0.6] * 3)
    fixed = {"athena": 0.3, "random": 0.3, "global": 0.1, "oracle": 0.5}
    got = {t["target"]: t for t in quality_stats.targets(methods, full, study, runs, fixed)}
    assert got["ATHENA at rho=0.3 >= full data + 5 points, paired 95% interval of ATHENA - "
               "full excluding 0"]["met"]
    assert got["ATHENA at rho=0.3 >= Random + 5 points, paired 95% interval of ATHENA - "
               "Random excluding 0"]["met"]
    assert not any(t.startswith("the screened ranking") for t in got)  # not retrained
    methods["athena_outlier"] = {"0.3": _cell([0.36, 0.5, 0.34])}  # 0.40, noisy
    fixed["athena_outlier"] = 0.3
    got = {t["target"]: t for t in quality_stats.targets(methods, full, study, runs, fixed)}
    screened = "the screened ranking (athena_outlier) at rho=0.3 >= "
    assert not got[screened + "full data + 5 points, paired 95% interval of athena_outlier - "
                   "full excluding 0"]["met"]  # +10 points on average, but the interval has 0
    assert "40.0% vs 30.0%" in got[screened + "Random + 5 points, paired 95% interval of "
                                   "athena_outlier - Random excluding 0"]["figures"]
    (others,) = [t for t in got.values() if t["target"].startswith("ATHENA >= ")]
    assert "pre-registered" in others["target"] and "global 60.0%" in others["figures"]
    assert not others["met"]  # Global at its 0.1 beats ATHENA at 0.3
    quality_stats._add_paired(methods, full, fixed)
    assert methods["global"]["0.1"]["minus_athena"]["mean"] == pytest.approx(0.1)
    assert methods["athena"]["0.3"]["full_minus_athena"]["mean"] == pytest.approx(-0.2)


def test_removal_stats_by_hand() -> None:
    truth = {"a": "clean", "b": "jitter", "c": "sloppy", "d": "hesitation", "e": "jitter"}
    outcome = {"demos": [{"episode_id": e, "kept": e in ("a", "c", "d")} for e in truth]}
    stats = quality.removal_stats(outcome, truth)  # removed b, e: both harmful, 2 of 2
    assert (stats["removed"], stats["harmful"], stats["removed_harmful"]) == (2, 2, 2)
    assert stats["precision"] == 1.0 and stats["recall"] == 1.0
    assert stats["removed_fraction_by_defect"] == {"clean": 0.0, "jitter": 1.0,
                                                    "hesitation": 0.0, "sloppy": 0.0}
    outcome = {"demos": [{"episode_id": e, "kept": e != "a"} for e in truth]}
    stats = quality.removal_stats(outcome, truth)
    assert (stats["precision"], stats["recall"]) == (0.0, 0.0)
    # removed a, b, e: 2 of the 3 removed are harmful, both harmful removed
    outcome = {"demos": [{"episode_id": e, "kept": e in ("c", "d")} for e in truth]}
    stats = quality.removal_stats(outcome, truth)
    assert (stats["precision"], stats["recall"]) == (2 / 3, 1.0)


@pytest.mark.slow
def test_tiny_quality_and_speed_benchmarks(tmp_path):
    results = tmp_path / "RESULTS.md"
    results.write_text("# results\n\n## Other section\n\nkept as is\n")
    q_out, s_out = tmp_path / "quality.json", tmp_path / "speed.json"
    assert main(["bench", "quality", "--tiny", "--jobs", "1", "--work", str(tmp_path / "q"),
                 "--out", str(q_out), "--results", str(results)]) == 0
    assert main(["bench", "speed", "--tiny", "--work", str(tmp_path / "s"), "--out",
                 str(s_out), "--results", str(results)]) == 0

    q = json.loads(q_out.read_text())
    s = q["settings"]
    assert {"command", "machine", "date", "settings", "full", "methods", "runs", "targets",
            "plots"} <= q.keys()
    assert q["failed_jobs"] == 0 and q["full"]["seeds"] == len(s["seeds"])
    tasks, n_demos = s["tasks"], s["demos"] * len(s["tasks"])
    assert sorted(q["methods"]) == sorted(quality.METHODS)
    for cells in q["methods"].values():
        assert sorted(cells) == [f"{r:g}" for r in s["rhos"]]
        for cell in cells.values():
            succ = cell["success"]
            lo, hi = succ["wilson95"]
            assert _rate(succ["mean"]) and _rate(lo) and _rate(hi) and lo <= succ["mean"] <= hi
            assert succ["trials"] == len(s["seeds"]) * len(tasks) * s["eval_episodes"]
            assert sorted(succ["per_task"]) == sorted(tasks)
            assert _rate(cell["precision"]) and _rate(cell["recall"])
            assert all(_rate(v) for v in cell["removed_fraction_by_defect"].values())
            assert _rate(cell["min_kept_fraction"])
    curated = [r for r in q["runs"] if r["method"] in quality.METHODS]
    assert len(curated) == len(quality.METHODS) * len(s["rhos"]) * len(s["seeds"])
    for r in curated:
        assert sorted(r["kept_per_task"]) == sorted(tasks)
        assert all(r["total_per_task"][t] == s["demos"] for t in tasks)
        assert all(0 <= r["kept_per_task"][t] <= s["demos"] for t in tasks)
        assert sum(r["total_per_task"].values()) == n_demos
        assert sum(r["kept_per_task"].values()) == n_demos - r["removed"]
        assert r["removed"] == math.floor(r["rho"] * n_demos + 0.5)
        assert 0 <= r["removed_harmful"] <= min(r["removed"], r["harmful"])
        assert _rate(r["mean_success"])
    assert sum(q["defect_counts"]["0"].values()) == n_demos
    assert all(isinstance(t["met"], bool) for t in q["targets"])
    check_against_the_runs(q, tmp_path / "q")
    assert q["plots"] and all(Path(p).stat().st_size > 0 for p in q["plots"])

    # Other ratios reuse one curation's scores: the same kept set as curate() at that ratio.
    data = tmp_path / "q" / "seed0" / "data"
    for method in ("tss", "athena"):
        ckpt = tmp_path / "q" / "seed0" / "ckpt" / "full"
        first = CurationOutcome.from_dict(json.loads(
            (tmp_path / "q" / "seed0" / "curation" / f"{method}_0.5.json").read_text()))
        direct = curate(data, method, 0.25, checkpoint=ckpt, config=first_config(tmp_path))
        assert quality.reselect(first, 0.25).kept_ids == direct.kept_ids

    sp = json.loads(s_out.read_text())
    summary = sp["summary"]
    assert [r["K"] for r in summary] == sp["settings"]["task_counts"]
    assert [r["N"] for r in summary] == sorted(r["N"] for r in summary)
    for r in summary:
        for stage in ("featurize", "hessian", "total"):
            assert r[stage]["athena_s"] > 0 and r[stage]["dense_s"] > 0
            assert math.isfinite(r[stage]["speedup"]) and r[stage]["speedup"] > 0
        assert r["featurize"]["dense_extrapolated"] == (r["featurize"]["dense_measured_samples"]
                                                        < r["N"])
        assert r["feature_max_rel_err"] < 1e-3  # the two featurizations agree (Eq. 5)
        assert all(v > 0 for v in r["peak_rss_mb"].values())
        assert all(v >= 0 for v in r["incremental_rss_mb"].values())
    assert len(sp["results"]) == 4 * len(summary)

    text = results.read_text()
    assert "## Other section\n\nkept as is" in text
    for heading in (quality.HEADING, "Speed: ATHENA vs unaccelerated"):
        assert text.count(f"## {heading}\n") == 1


def test_retrained_subsets_by_hand() -> None:
    from athena_ros.bench.quality_jobs import retrained

    s = {"rhos": [0.25, 0.5], "methods": ["athena", "random", "tss"],
         "secondary_methods": ["athena", "random"], "retrain_methods": None}
    assert retrained(s) == [(0.25, "athena"), (0.25, "random"), (0.5, "athena"),
                            (0.5, "random"), (0.5, "tss")]
    assert retrained({**s, "retrain_methods": ["athena", "tss"]}) == [
        (0.25, "athena"), (0.5, "athena"), (0.5, "tss")]
    assert len(retrained({**s, "secondary_methods": None})) == 6


@pytest.mark.slow
def test_a_one_seed_run_on_two_cores_curates_as_one_core_does(tmp_path):
    """The one-seed run spreads its rollouts and curations over the pool's second worker
    (``bench.quality_curations``); every rollout and every method's scores stay the same."""
    common = ["bench", "quality", "--tiny", "--signal-only", "--results", ""]
    runs = {}
    for jobs in (1, 2):
        work = tmp_path / f"jobs{jobs}"
        assert main([*common, "--jobs", str(jobs), "--work", str(work),
                     "--out", str(tmp_path / f"q{jobs}.json")]) == 0
        seed_dir = work / "seed0"
        rollouts = json.loads((seed_dir / "rollouts.json").read_text())["tasks"]
        scores = {p.name: [(d["episode_id"], d["score"], d["kept"])
                           for d in json.loads(p.read_text())["demos"]]
                  for p in sorted((seed_dir / "curation").glob("*.json"))}
        runs[jobs] = rollouts, scores
    (rollouts1, scores1), (rollouts2, scores2) = runs[1], runs[2]
    assert rollouts1 == rollouts2
    assert sorted(scores1) == sorted(f"{m}_0.5.json" for m in quality.METHODS)
    assert scores1 == scores2
