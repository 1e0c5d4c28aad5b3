"""Demo-SCORE's classifier on a case with a known answer: rollout states that separate
successes from failures; demos in the success region must score high."""

from __future__ import annotations

import numpy as np
import pytest

from athena_ros.curation.demo_score import DemoScoreSettings, _folds, demo_score


def _episodes(rng, centre, n, length=30, dim=4):
    return [centre + 0.3 * rng.standard_normal((length, dim)) for _ in range(n)]


@pytest.mark.parametrize("hidden", [0, 16])
def test_demos_in_the_success_region_score_high(hidden):
    rng = np.random.default_rng(0)
    good, bad = np.array([1.0, 0, 0, 0]), np.array([-1.0, 0, 0, 0])
    rollouts = _episodes(rng, good, 4) + _episodes(rng, bad, 12)  # successes are rare
    labels = [True] * 4 + [False] * 12
    demos = _episodes(rng, good, 5) + _episodes(rng, bad, 5)
    out = demo_score(rollouts, labels, demos,
                     DemoScoreSettings(hidden=hidden, epochs=40, lr=1e-2, batch_size=64))
    assert (out.scores[:5] > 0.8).all() and (out.scores[5:] < 0.2).all(), out.scores
    assert 1 <= out.epochs <= 40 and len(out.cv_loss) == 40


def test_cross_validation_stops_before_overfitting_label_noise():
    """Labels independent of the states: held-out loss cannot improve for long, so the chosen
    epoch is early and the scores stay near the 0.5 of balanced classes."""
    rng = np.random.default_rng(1)
    rollouts = [rng.standard_normal((20, 6)) for _ in range(12)]
    labels = [bool(i % 2) for i in range(12)]
    demos = [rng.standard_normal((20, 6)) for _ in range(6)]
    out = demo_score(rollouts, labels, demos, DemoScoreSettings(hidden=64, epochs=40, lr=1e-2,
                                                                weight_decay=0.0))
    assert out.epochs < 40 and np.all(np.abs(out.scores - 0.5) < 0.25), (out.epochs, out.scores)
    assert out.cv_loss[-1] > min(out.cv_loss)


def test_folds_are_stratified_and_refusals():
    labels = np.array([True] * 3 + [False] * 7)
    folds = _folds(labels, 3, 0)
    assert sorted(np.concatenate(folds).tolist()) == list(range(10))
    assert all(labels[f].any() and (~labels[f]).any() for f in folds)
    one_class = demo_score([np.zeros((3, 2))] * 2, [False, False], [np.zeros((3, 2))] * 2)
    assert one_class.epochs == 0 and one_class.scores.tolist() == [0.0, 0.0]
    with pytest.raises(ValueError, match="labels"):
        demo_score([np.zeros((3, 2))] * 2, [True], [np.zeros((3, 2))])
