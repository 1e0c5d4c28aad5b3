"""Baselines of App. B.3 on hand-made trajectories."""

from __future__ import annotations

import numpy as np
import pytest

from athena_ros.curation.baselines import (
    distillation_scores,
    oracle_scores,
    random_scores,
    resample,
    tss_frame_scores,
    tss_scores,
)


def _const(t: int, value: float = 1.0) -> np.ndarray:
    return np.full((t, 14), value)


def test_random_is_seeded():
    np.testing.assert_array_equal(random_scores(5, 3), random_scores(5, 3))
    assert not np.array_equal(random_scores(5, 3), random_scores(5, 4))


def test_oracle_prefers_shorter():
    np.testing.assert_array_equal(oracle_scores([_const(5), _const(3), _const(9)]), [-5, -3, -9])


def test_tss_by_hand():
    a = _const(3)
    a[1, 0] = -1.0  # arm vector [-1, 1, ...] (12 dims) vs all-ones: cos = 10/12
    a[2, 6] = 0.0  # left gripper closes by 1 at t = 2
    a[2, 13] = 0.5  # right gripper closes by 0.5 at t = 2
    frames = tss_frame_scores(a, gamma=1.0)
    np.testing.assert_allclose(frames, [1 - 10 / 12, (1 - 10 / 12) + 1.0 + 0.5])
    np.testing.assert_allclose(tss_frame_scores(a, gamma=2.0)[1], (1 - 10 / 12) + 3.0)
    still = _const(4)
    scores = tss_scores([still, a])
    np.testing.assert_allclose(scores, [0.0, frames.mean()])
    np.testing.assert_allclose(tss_scores([a], aggregate="sum"), [frames.sum()])
    # gripper dims 6, 13 are not arm dims: changing them alone leaves the cosine term at 0
    g = _const(2)
    g[1, 6] = 0.2
    np.testing.assert_allclose(tss_frame_scores(g), [0.8])


def test_tss_zero_arm_vectors():
    z = np.zeros((3, 14))
    z[2, :6] = 1.0
    np.testing.assert_allclose(tss_frame_scores(z), [0.0, 1.0])


def test_distillation_deviation_from_task_mean():
    base = np.linspace(0, 1, 10)[:, None] * np.ones((1, 14))
    off = base + 1.0
    long = np.linspace(0, 1, 20)[:, None] * np.ones((1, 14))  # same path, twice the frames
    demos = [base, off, long, _const(5, 7.0)]
    tasks = ["A", "A", "A", "B"]
    scores = distillation_scores(demos, tasks, length=10)
    mu = (base + off + base) / 3  # long resamples exactly onto base
    expect = [np.linalg.norm(base - mu), np.linalg.norm(off - mu), np.linalg.norm(base - mu), 0]
    np.testing.assert_allclose(scores, expect, atol=1e-12)
    np.testing.assert_allclose(resample(long, 10), base, atol=1e-12)


def test_bad_trajectories():
    with pytest.raises(ValueError, match=r"demo 1: actions of shape \(4, 7\)"):
        oracle_scores([_const(3), np.ones((4, 7))])
    with pytest.raises(ValueError, match="T>=2"):
        tss_frame_scores(_const(1))
    bad = _const(3)
    bad[0, 0] = np.nan
    with pytest.raises(FloatingPointError, match="demo 0"):
        distillation_scores([bad], ["A"])
