"""Smoke test: tiny configurations of ``bench quality`` and ``bench speed`` write well-formed
JSON (keys, shapes, rates and precision / recall in [0, 1], per-task counts that add up) and
their RESULTS.md sections."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import pytest

from athena_ros.bench import quality
from athena_ros.cli import main
from athena_ros.curation.job import CurationOutcome, curate
from athena_ros.influence.config import InfluenceConfig


def first_config(tmp_path: Path) -> InfluenceConfig:
    """The influence config the benchmark curated with (its feature store, seed 0)."""
    cfg = InfluenceConfig.from_yaml("config/influence.yaml")
    return dataclasses.replace(
        cfg, store=dataclasses.replace(cfg.store, root=str(tmp_path / "q" / "seed0" / "features")))


def _rate(x: float) -> bool:
    return 0.0 <= x <= 1.0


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
