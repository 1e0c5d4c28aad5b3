"""Eq. 2 performance influence and MII (Prop. 4.1, Alg. 1) on hand-computed examples."""

from __future__ import annotations

import numpy as np
import pytest

from athena_ros.influence.config import MIIConfig
from athena_ros.influence.mii import demo_scores, group_ranks, mii_scores, split_influence
from athena_ros.influence.score import episode_scores, performance_influence

# rollouts rA1 (+1), rA2 (-1), rB (+1), rC (-1); demos a1, a2 (task A), b1, b2 (B), c1 (C)
S = np.array(
    [
        [2.0, 1.0, 0.0, 3.0, 1.0],
        [1.0, 2.0, 1.0, 0.0, 2.0],
        [0.0, 1.0, 4.0, 2.0, 1.0],
        [1.0, 0.0, 2.0, 1.0, 3.0],
    ]
)
R = np.array([1, -1, 1, -1])
H = np.array([2, 1, 1, 2, 1])
DEMO_TASKS = ["A", "A", "B", "B", "C"]
ROLLOUT_TASKS = ["A", "A", "B", "C"]
EPS = 0.01


def test_local_and_cross_influence_by_hand():
    local, cross = split_influence(S, R, H, DEMO_TASKS, ROLLOUT_TASKS)
    np.testing.assert_allclose(local, [0.5, -1.0, 4.0, 1.0, -3.0])
    np.testing.assert_allclose(cross, [-0.5, 1.0, -3.0, 1.0, 0.0])


def test_mii_three_tasks_by_hand():
    out = demo_scores(S, R, H, DEMO_TASKS, ROLLOUT_TASKS, MIIConfig("mii", EPS))
    # local ranks within task: a1 1, a2 2 | b1 1, b2 2 | c1 1 -> 1 - r / n_c, floored at eps
    np.testing.assert_allclose(out.u_local, [0.5, EPS, 0.5, EPS, EPS])
    # cross ranks within task: a2 1, a1 2 | b2 1, b1 2 | c1 1 -> 1 - r / (n - n_c)
    np.testing.assert_allclose(out.u_cross, [1 / 3, 2 / 3, 1 / 3, 2 / 3, 3 / 4])
    np.testing.assert_allclose(out.score, [1 / 6, EPS * 2 / 3, 1 / 6, EPS * 2 / 3, EPS * 3 / 4])


def test_global_is_eq2_by_hand():
    np.testing.assert_allclose(performance_influence(S, R, H), [0.0, 0.0, 0.25, 0.5, -0.75])
    out = demo_scores(S, R, H, DEMO_TASKS, ROLLOUT_TASKS, MIIConfig("global", EPS))
    np.testing.assert_allclose(out.score, [0.0, 0.0, 0.25, 0.5, -0.75])


def test_epsilon_floor_keeps_every_utility_positive():
    out = mii_scores(np.array([3.0, 2.0, 1.0]), np.array([1.0, 2.0, 3.0]), ["A", "A", "A"], 0.05)
    np.testing.assert_allclose(out.u_local, [2 / 3, 1 / 3, 0.05])
    with pytest.raises(ValueError, match="epsilon"):
        mii_scores(np.zeros(2), np.zeros(2), ["A", "B"], 0.0)


def test_ties_share_the_best_rank():
    np.testing.assert_array_equal(group_ranks(np.array([1.0, 5.0, 1.0, 0.0]), list("AAAA")),
                                  [2, 1, 2, 4])
    np.testing.assert_array_equal(group_ranks(np.array([1.0, 1.0, 2.0, 2.0]), list("ABAB")),
                                  [2, 2, 1, 1])
    out = mii_scores(np.array([1.0, 1.0, 0.0]), np.array([0.0, 0.0, 0.0]), list("AAA"), 1e-3)
    assert out.u_local[0] == out.u_local[1] == pytest.approx(2 / 3)


def test_single_task_reduces_to_local_influence():
    rng = np.random.default_rng(0)
    s = rng.standard_normal((6, 9))
    r = np.array([1, -1, 1, 1, -1, 1])
    h = rng.integers(1, 9, size=9)
    out = demo_scores(s, r, h, ["t"] * 9, ["t"] * 6, MIIConfig("mii", 1e-3))
    assert out.cross is None and out.u_cross is None
    local = (r @ s) / h
    np.testing.assert_allclose(out.local, local)
    np.testing.assert_array_equal(np.argsort(-out.score, kind="stable"), np.argsort(-local))
    # local influence with one task is Eq. 2 up to the positive factor 1/m
    np.testing.assert_allclose(performance_influence(s, r, h) * 6, local)


def test_empty_task_group_is_a_clear_error():
    with pytest.raises(ValueError, match="task 'C' has 1 demos but no rollouts"):
        split_influence(S[:3], R[:3], H, DEMO_TASKS, ROLLOUT_TASKS[:3])
    with pytest.raises(ValueError, match="no demonstrations"):
        split_influence(np.zeros((2, 0)), R[:2], [], [], ROLLOUT_TASKS[:2])


def test_bad_returns_lengths_and_features():
    with pytest.raises(ValueError, match=r"\+1/-1"):
        performance_influence(S, np.array([1, 0, 1, 1]), H)
    with pytest.raises(ValueError, match="positive"):
        performance_influence(S, R, np.array([2, 0, 1, 1, 1]))
    with pytest.raises(ValueError, match="unknown scoring method"):
        demo_scores(S, R, H, DEMO_TASKS, ROLLOUT_TASKS, MIIConfig("best", EPS))
    phi = np.ones((2, 3))
    phi[1, 2] = np.inf
    with pytest.raises(FloatingPointError, match="rollout features"):
        episode_scores(None, phi, np.ones((2, 3)))
