"""bench store's ranking comparison: what decides whether the smaller form is within
tolerance (the full run is in RESULTS.md; `athena-ros bench store --quick` runs it in seconds)."""

from __future__ import annotations

import pytest

from athena_ros.bench.store import compare


def _run(scores: list[float], removed: list[str]) -> dict:
    return {"scores": {f"d{i}": s for i, s in enumerate(scores)}, "removed": removed}


def test_compare_sees_a_swap_and_a_changed_removal() -> None:
    ref = _run([0.1, 0.2, 0.3, 0.4], ["d0"])
    same = compare(ref, _run([0.1, 0.2, 0.3, 0.4], ["d0"]))
    assert same == {"spearman": pytest.approx(1.0), "removed_overlap": 1.0,
                    "max_change_sd": 0.0, "same_removed": True}
    swapped = compare(ref, _run([0.2, 0.1, 0.3, 0.4], ["d1"]))
    assert swapped["spearman"] == pytest.approx(0.8)  # 1 - 6 * 2 / (4 * 15)
    assert swapped["removed_overlap"] == 0.0 and not swapped["same_removed"]
    assert swapped["max_change_sd"] == pytest.approx(0.1 / 0.1118034, rel=1e-6)
