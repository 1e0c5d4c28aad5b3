"""The signal study's ranking figures against hand-computed values (``bench.signal``)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from athena_ros.bench import signal

LENGTHS = [10, 10, 20, 20, 30, 30]
TASKS = ["a"] * 6
HARMFUL = np.array([True, False, True, False, True, False])
SCORES = np.array([1.0, 2.0, 5.0, 3.0, 0.0, 9.0])


def test_auc_by_hand():
    # harmful scores 1, 5, 0 vs benign 2, 3, 9: 1 is below all 3, 5 below 9 only, 0 below all 3
    assert signal.auc(SCORES, HARMFUL) == pytest.approx(7 / 9)
    assert signal.auc(np.array([1.0, 1.0]), np.array([True, False])) == 0.5  # a tie is 1/2
    assert signal.auc(SCORES, np.zeros(6, dtype=bool)) is None  # no pair to compare


def test_length_strata_only_compare_demos_of_similar_length():
    st = signal.strata(LENGTHS, TASKS)
    assert list(st) == ["a:0", "a:0", "a:1", "a:1", "a:2", "a:2"]
    # pairs within strata: (1 < 2) yes, (5 < 3) no, (0 < 9) yes
    assert signal.auc(SCORES, HARMFUL, st[:, None] == st[None, :]) == pytest.approx(2 / 3)
    two_tasks = signal.strata([1, 2, 3, 1, 2, 3], ["a", "a", "a", "b", "b", "b"])
    assert len(set(two_tasks)) == 6  # strata never mix tasks


def test_a_pure_length_score_has_no_signal_once_length_is_controlled():
    lengths = np.array([10, 30, 12, 28, 11, 31, 40, 5], dtype=float)
    harmful = lengths > 20  # the harmful demos are the long ones
    tasks = ["a"] * 4 + ["b"] * 4
    scores = 3.0 - 0.1 * lengths + np.array([0, 0, 0, 0, 1, 1, 1, 1])  # Oracle-like: -length
    q = signal.ranking_quality(scores, np.where(harmful, "jitter", "clean"), lengths, tasks)
    assert q["auc"] > 0.8
    assert q["auc_resid"] == pytest.approx(0.5)  # residuals all 0: every pair ties
    np.testing.assert_allclose(signal.length_residuals(scores, lengths, tasks), 0, atol=1e-12)


def test_each_harmful_kind_is_judged_against_the_benign_demos_alone():
    # one ranking removes jitter first and keeps blind first: "all harmful" averages that to
    # chance, the per-kind view shows both
    defects = ["clean"] * 6 + ["jitter"] * 3 + ["blind"] * 3
    lengths = [10, 10, 20, 20, 30, 30] + [10, 20, 30] * 2
    scores = [5.0, 6.0] * 3 + [1.0] * 3 + [9.0] * 3
    tasks = ["a"] * 12
    assert signal.ranking_quality(scores, defects, lengths, tasks, ("jitter", "blind"))[
        "auc_strata"] == pytest.approx(0.5)
    assert signal.kind_quality(scores, defects, lengths, tasks, ("jitter", "blind")) == {
        "jitter": 1.0, "blind": 0.0}


def test_the_per_seed_table_shows_every_seed_and_the_worst():
    study = {"methods": {"athena": {}, "jerk": {}}, "per_seed": {
        "101": {"athena": {"auc_strata": 0.4, "auc_strata/jitter": 0.5, "auc_strata/blind": 0.3},
                "jerk": {"auc_strata": 0.6}},
        "100": {"athena": {"auc_strata": 0.9, "auc_strata/jitter": 1.0, "auc_strata/blind": 0.8}}}}
    text = signal.per_seed_markdown(study, ("jitter", "blind"))
    assert text.startswith("Per seed (100 / 101)")
    assert "| athena | 0.90 / 0.40 (worst 0.40) | 1.00 / 0.50 (worst 0.50) | 0.80 / 0.30 " in text
    assert "| jerk | - / 0.60 | - / - | - / - |" in text
    assert signal.per_seed_markdown({"methods": {}, "per_seed": {}}, ("jitter",)) == ""


def test_the_seed_rows_give_precision_and_youden_j_of_each_cut(tmp_path):
    import json

    seed = tmp_path / "seed7"
    (seed / "curation").mkdir(parents=True)
    info = {"h1": "jitter", "h2": "blind", "b1": "clean", "b2": "clean", "b3": "mode_mix"}
    (seed / "demos.json").write_text(json.dumps(
        {e: {"task": "a", "length": 10, "defect": d} for e, d in info.items()}))
    # removed at 0.4: h1, b1 -> 1 of 2 harmful, 1 of 3 benign: J = 1/2 - 1/3
    kept = {"h1": False, "h2": True, "b1": False, "b2": True, "b3": True}
    (seed / "curation" / "athena_0.4.json").write_text(json.dumps({"demos": [
        {"episode_id": e, "score": float(k), "kept": kept[e]} for k, e in enumerate(info)]}))
    s = {"methods": ["athena"], "rhos": [0.4], "harmful": ["jitter", "blind"]}
    row = signal._seed_rows(seed, s)["athena"]
    assert row["precision_0.4"] == pytest.approx(0.5)
    assert row["youden_0.4"] == pytest.approx(1 / 2 - 1 / 3)


def test_ablation_rows_of_later_runs_join_the_table(tmp_path):
    from athena_ros.bench.ablate import record

    path = tmp_path / "ablations.json"
    record(path, {"seeds3": {"athena": {"0": {"auc": 0.5}}}})
    record(path, {"seeds3": {"athena": {"1": {"auc": 0.6}}, "athena_outlier": {"1": {"auc": 0.7}}},
                  "as_given": {"athena": {"1": {"auc": 0.4}}}})
    table = record(path, {"seeds3": {"athena": {"0": {"auc": 0.55}}}})  # seed 0 again
    assert table == json.loads(path.read_text()) == {
        "seeds3": {"athena": {"0": {"auc": 0.55}, "1": {"auc": 0.6}},
                   "athena_outlier": {"1": {"auc": 0.7}}},
        "as_given": {"athena": {"1": {"auc": 0.4}}}}
