"""``bench segments`` (issue 37, "Measure it"): the training sets at one share of frames,
the per-frame baselines and the paired table on hand-made inputs, and the whole bench at a
tiny size (real simulator, real training and influence, one seed)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from athena_ros.bench import segments
from athena_ros.bench.segments_arms import (
    arm_results,
    baselines,
    demo_removal,
    location,
    paired_table,
    removed_share,
)
from athena_ros.curation.segment import SegmentParams


def _result(scores: dict[str, float]) -> dict:
    return {"ratio": 0.1, "granularity": "segment", "frames": [],
            "demos": [{"episode_id": e, "task": "t", "score": s, "kept": True}
                      for e, s in scores.items()]}


def test_whole_demo_removal_removes_the_lowest_demos_nearest_the_frame_share() -> None:
    lengths = {"a": 100, "b": 50, "c": 30, "d": 20}  # 200 frames
    result = _result({"a": 0.0, "b": -2.0, "c": -1.0, "d": 1.0})
    # rho 0.2: 40 frames; b (50) alone is 10 off, nothing is 40 off: b goes
    kept = {d["episode_id"]: d["kept"] for d in demo_removal(result, lengths, 0.2)["demos"]}
    assert kept == {"a": True, "b": False, "c": True, "d": True}
    # rho 0.4: 80 frames; b + c = 80 exactly
    out = demo_removal(result, lengths, 0.4)
    assert [d["episode_id"] for d in out["demos"] if not d["kept"]] == ["b", "c"]
    assert removed_share(out, lengths) == pytest.approx(0.4)
    assert removed_share(demo_removal(result, lengths, 0.0), lengths) == 0.0


def test_every_arm_takes_the_same_share_of_frames() -> None:
    rng = np.random.default_rng(0)
    lengths = {f"d{i}": 60 + 10 * i for i in range(6)}
    utility = {e: rng.normal(size=n) for e, n in lengths.items()}
    utility["d2"][10:40] -= 5.0  # a harmful stretch
    result = _result({e: float(u.mean()) for e, u in utility.items()})
    arms = arm_results(result, utility, lengths, SegmentParams(smooth=3, min_length=5), 0.1,
                       {})
    shares = {a: removed_share(r, lengths) for a, r in arms.items()}
    assert shares["full"] == 0.0
    assert shares["weights"] == pytest.approx(0.1, abs=1e-9)
    assert shares["segment"] == pytest.approx(0.1, abs=0.5 / sum(lengths.values()))
    assert abs(shares["demo"] - 0.1) <= 0.5 * max(lengths.values()) / sum(lengths.values())
    seg = {f["episode_id"]: f for f in arms["segment"]["frames"]}
    cut = [(s["start"], s["stop"]) for s in seg["d2"]["stretches"] if not s["kept"]]
    assert cut and cut[0][0] <= 12 and cut[0][1] >= 38  # the planted stretch is trimmed


def test_baselines_find_a_jitter_burst_and_location_scores_it() -> None:
    rng = np.random.default_rng(1)
    t = np.linspace(0, 1, 120)
    smooth_path = np.stack([np.sin(3 * t), np.cos(2 * t)], 1)
    actions = {f"d{i}": smooth_path + 0.001 * rng.normal(size=smooth_path.shape)
               for i in range(4)}
    actions["d0"][50:70] += 0.2 * rng.normal(size=(20, 2))  # the burst
    scores = baselines(actions, dict.fromkeys(actions, "t"), window=3)
    got = location(scores, {"d0": [[50, 70]]}, {"d0": "jitter_burst"})
    assert got["jerk"]["auc"] > 0.95 and got["deviation"]["auc"] > 0.95
    assert got["jerk"]["per_kind"] == {"jitter_burst": {"auc": got["jerk"]["auc"], "demos": 1}}


def test_the_paired_table_applies_the_three_point_target() -> None:
    evals = {s: {"full": 0.5, "segment": 0.6 + 0.01 * s, "weights": 0.55, "demo": 0.5}
             for s in range(6)}
    t = paired_table(evals)
    assert t["target"]["met"] and t["target"]["seeds"] == 6
    assert t["paired"]["segment - demo"]["mean"] == pytest.approx(0.125)
    evals = {s: {**v, "segment": 0.52 + (0.1 if s % 2 else -0.1)} for s, v in evals.items()}
    assert not paired_table(evals)["target"]["met"]


def test_evaluation_seeds_are_refused_without_the_evaluation_flag() -> None:
    with pytest.raises(SystemExit, match="evaluation seeds"):
        segments.main(["--seeds", "3", "--report-only"])
    with pytest.raises(SystemExit, match="development seeds"):
        segments.main(["--seeds", "100", "--evaluation", "--report-only"])


SMALL = ("projection: {k_in: 8, k_out: 8}\nfeaturize: {num_draws: 1}\n"
         "hessian: {rank: 8, oversampling: 4}\n")


def test_the_bench_at_a_tiny_size(tmp_path: Path) -> None:
    config = tmp_path / "small.yaml"
    config.write_text(SMALL)
    work = tmp_path / "work"
    common = ["--tiny", "--seeds", "100", "--retrain", "--rho", "0.1", "--work", str(work),
              "--influence", str(config)]
    assert segments.main([*common, "--arms", "full", "segment"]) == 0  # one process's share
    assert not (work / "seed100" / "segments_retrain_0.1.json").exists()
    assert sorted(p.name for p in (work / "seed100" / "eval").iterdir()) == [
        "full.json", "segment_0.1.json"]
    assert segments.main(common) == 0  # the others; full and segment are not redone
    row = json.loads((work / "seed100" / "segments_retrain_0.1.json").read_text())
    assert row["local_demos"] > 0 and 0 < row["defective_share"] < 0.5
    for name in ("athena", "athena_raw", "jerk", "deviation"):
        assert 0.0 <= row["location"][name]["auc"] <= 1.0
        assert not row["location"][name]["missing"]
        per_task = row["location_per_task"][name]
        assert set(per_task) <= {"lift_right", "transfer_cube"} and per_task
    shares = row["retrain"]["share_removed"]
    assert shares["full"] == 0 and shares["weights"] == pytest.approx(0.1, abs=1e-6)
    assert shares["segment"] == pytest.approx(0.1, abs=0.02)
    assert set(row["retrain"]["success"]) == {"full", "segment", "weights", "demo"}
    for arm in ("segment", "weights", "demo"):  # trained from the same start, same budget
        cfg = json.loads((work / "seed100" / "ckpt" / f"{arm}_0.1" / "config.json").read_text())
        assert cfg["step"] == 30 and cfg["curation"]["arm"] == f"{arm}_0.1"
    trimmed = json.loads((work / "seed100" / "ckpt" / "segment_0.1" / "config.json")
                         .read_text())["curation"]
    assert trimmed["granularity"] == "segment" and trimmed["trimmed_demos"] > 0
    report = json.loads((work / "segments.json").read_text())
    assert report["per_seed"]["100"]["seed"] == 100
