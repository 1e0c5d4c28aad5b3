"""Action smoothness of each demo: the offline scorer a user tries first against tremor.

Two classic measures of a trajectory's smoothness, on the recorded action labels (T x d):

* **jerk**: ``J_i = mean_{t,d} (Delta^3 a_{t,d} / s_d)^2``, the mean squared third difference
  of the actions, each dimension divided by its action scale ``s_d`` (the pooled standard
  deviation of that dimension over the task's demos, so radians and normalized gripper units
  weigh alike);
* **SPARC**, the spectral arc length of the speed profile (Balasubramanian et al. 2015,
  "On the analysis of movement smoothness"): with ``v(t) = ||Delta a_t / s|| f_s`` and its
  normalized Fourier magnitude ``V^(f) = |V(f)| / |V(0)|``, ``SPARC = -int_0^{f_c'}
  sqrt((1 / f_c')^2 + (dV^/df)^2) df``, ``f_c'`` the last frequency below ``f_c`` where
  ``V^ >= `` the amplitude threshold. 0 is the smoothest; more negative is less smooth.

Scores for ``select.select`` are higher = kept first, comparable across tasks: the log jerk
ratio to the task's median demo, negated, and SPARC minus the task's median SPARC. A demo with
a rough action profile is removed first.

SPARC was made for single discrete movements; on a demo of several motions with stops it
sees a strong tremor, but a weak one that keeps the speed off zero between the motions reads
as smoother (the spectrum's DC part grows). Jerk sees both (tests/test_curation_scorers.py).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from athena_ros.curation.baselines import check_actions

CONTROL_HZ = 50.0  # the actions' rate (the simulator's and ALOHA's)
SPARC_CUTOFF_HZ = 10.0  # f_c: human movement has no voluntary content above it
SPARC_AMPLITUDE = 0.05  # the amplitude threshold of the adaptive cut-off f_c'
SPARC_PAD = 4  # zero padding: FFT length 2^(ceil(log2 T) + pad)


def action_scale(actions: Sequence[np.ndarray]) -> np.ndarray:
    """Per dimension: the standard deviation of the actions pooled over ``actions``; a
    dimension that never moves gets scale 1 (its differences are zero anyway)."""
    pooled = np.concatenate([np.asarray(a, dtype=np.float64) for a in actions])
    scale = pooled.std(axis=0)
    return np.where(scale > 1e-9, scale, 1.0)


def jerk(actions: np.ndarray, scale: np.ndarray) -> float:
    """``mean_{t,d} (Delta^3 a_{t,d} / s_d)^2`` over the T - 3 third differences."""
    a = np.asarray(actions, dtype=np.float64) / scale
    if a.shape[0] < 4:
        raise ValueError(f"jerk needs at least 4 actions, got {a.shape[0]}")
    return float(np.mean(np.diff(a, n=3, axis=0) ** 2))


def speed_profile(actions: np.ndarray, scale: np.ndarray, hz: float = CONTROL_HZ) -> np.ndarray:
    """``v_t = ||(a_{t+1} - a_t) / s|| hz``: the speed of the scaled action trajectory."""
    a = np.asarray(actions, dtype=np.float64) / scale
    return np.linalg.norm(np.diff(a, axis=0), axis=1) * hz


def sparc(speed: np.ndarray, hz: float = CONTROL_HZ, cutoff: float = SPARC_CUTOFF_HZ,
          amplitude: float = SPARC_AMPLITUDE, pad: int = SPARC_PAD) -> float:
    """Spectral arc length of a speed profile (Balasubramanian et al. 2015, their reference
    implementation's discretization): the arc length of the normalized magnitude spectrum on
    ``[f_lo, f_c']``, frequencies scaled by the band's width."""
    v = np.asarray(speed, dtype=np.float64)
    if v.ndim != 1 or len(v) < 2:
        raise ValueError(f"SPARC needs a speed profile of >= 2 samples, got shape {v.shape}")
    if not np.any(v > 0):
        return 0.0  # no motion: nothing rough about it
    n = int(2 ** (np.ceil(np.log2(len(v))) + pad))
    f = np.arange(n) * hz / n
    mag = np.abs(np.fft.fft(v, n))
    mag /= mag.max()
    band = f <= cutoff
    f, mag = f[band], mag[band]
    above = np.flatnonzero(mag >= amplitude)
    f, mag = f[above[0]: above[-1] + 1], mag[above[0]: above[-1] + 1]
    if len(f) < 2:
        return 0.0
    return -float(np.sum(np.sqrt((np.diff(f) / (f[-1] - f[0])) ** 2 + np.diff(mag) ** 2)))


def _by_task(tasks: Sequence[str], n: int) -> dict[str, np.ndarray]:
    if len(tasks) != n:
        raise ValueError(f"{n} demos but {len(tasks)} task labels")
    t = np.asarray(tasks, dtype=object)
    return {task: np.flatnonzero(t == task) for task in sorted(set(tasks))}


def jerk_scores(actions: Sequence[np.ndarray], tasks: Sequence[str]) -> np.ndarray:
    """``-log(J_i / median_task J)``: the jerkiest demos of each task removed first."""
    acts = check_actions(actions, min_len=4, width=None)
    out = np.empty(len(acts))
    for idx in _by_task(tasks, len(acts)).values():
        scale = action_scale([acts[i] for i in idx])
        logs = np.log(np.array([jerk(acts[i], scale) for i in idx]) + 1e-300)
        out[idx] = -(logs - np.median(logs))
    return out


def sparc_scores(actions: Sequence[np.ndarray], tasks: Sequence[str]) -> np.ndarray:
    """``SPARC_i - median_task SPARC``: the least smooth speed profiles removed first."""
    acts = check_actions(actions, min_len=2, width=None)
    out = np.empty(len(acts))
    for idx in _by_task(tasks, len(acts)).values():
        scale = action_scale([acts[i] for i in idx])
        values = np.array([sparc(speed_profile(acts[i], scale)) for i in idx])
        out[idx] = values - np.median(values)
    return out
