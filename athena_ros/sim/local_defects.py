"""Defect kinds that are local in time: a stretch of an otherwise clean demo is defective.

Each records where, as ground truth: ``defect_frames``, a list of half-open ranges
``[start, stop)`` of the recorded sample index (row ``t`` of the episode's actions, one per
``/action`` message; the rows :func:`athena_ros.episodes.reader.load_episodes` reads back).
All of them are recoverable: the task still gets done.

- ``pause``: the operator stops once, between two motions mid-task, and holds the pose for
  ``steps`` control steps (default 25-75: 0.5-1.5 s at 50 Hz). The frames are the held ones:
  their actions are one constant pose.
- ``jitter_burst``: the jitter defect's noisy leader arm, during one phase only (one of
  ``phases`` the plan has, drawn uniformly; default approach, lift, carry): AR(1) label
  noise of ``std`` rad per arm joint (``gripper_std`` on the grippers, ``correlation`` per
  step) on that phase's frames. As with jitter, the follower executes the clean targets, so
  states are clean and only the recorded labels are wrong there.
- ``regrasp``: a failed first grasp: the gripper closes on air ``miss_height`` m above the
  grasp point (the fingertips clear of the cube's top), rises as if holding the cube, opens
  above it, then grasps it as the clean expert does. The frames are the failed attempt's
  (``miss_*`` phases of :meth:`athena_ros.sim.experts.Planner.missed_grasp`).
- ``idle_ends``: the robot holds still before the task starts and/or after it ends (``ends``
  drawn uniformly; ``steps`` held frames at each end, default 20-45). The frames are the
  added idle ones (a clean demo already ends with a short hold; it is not counted).

Lengths are cut to the task's ``max_steps`` (what is recorded is what the truth says).
The defaults below apply to any strength a config leaves out. They live here, not in
config/sim_tasks.yaml: that file's digest keys every pretrained base
(``policy.base.Recipe.key``), so listing them there rebuilt the shipped base for nothing.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from athena_ros.sim.experts import PlanOptions, Segment

LOCAL_DEFECTS = ("pause", "jitter_burst", "regrasp", "idle_ends")
KEY = "defect_frames"  # the ground-truth key of the defective frames

DEFAULTS: dict[str, dict[str, Any]] = {
    "pause": {"steps": [25, 75]},
    "jitter_burst": {"phases": ["approach", "lift", "carry"], "std": 0.04,
                     "gripper_std": 0.1, "correlation": 0.9},
    "regrasp": {"miss_height": [0.045, 0.065]},
    "idle_ends": {"steps": [20, 45], "ends": ["start", "end", "both"]},
}


def with_defaults(defect: str, params: dict[str, Any]) -> dict[str, Any]:
    """``params`` over the kind's defaults (a config need not name every strength)."""
    return {**DEFAULTS[defect], **params}


def spans(segments: list[Segment]) -> list[tuple[str, int, int]]:
    """(phase, start, stop) of every segment in the interpolated action index."""
    out, t = [], 0
    for seg in segments:
        out.append((seg.phase, t, t + seg.steps))
        t += seg.steps
    return out


def plan_options(defect: str, params: dict[str, Any], rng: np.random.Generator
                 ) -> tuple[PlanOptions, dict[str, Any]]:
    """Regrasp's miss height; the other local kinds plan as the clean expert."""
    if defect != "regrasp":
        return PlanOptions(), {}
    height = float(rng.uniform(*params["miss_height"]))
    return PlanOptions(miss_height=height), {"miss_height": round(height, 5)}


def edit_segments(defect: str, segments: list[Segment], params: dict[str, Any],
                  rng: np.random.Generator, max_steps: int, start: np.ndarray | None
                  ) -> tuple[list[Segment], dict[str, Any]]:
    """The local kind's edit of the plan and its ``defect_frames`` (``start``: the joint
    targets at reset, the pose an idle start holds)."""
    out = [Segment(s.phase, s.steps, s.target.copy()) for s in segments]
    budget = max_steps - sum(s.steps for s in out)
    if defect == "pause":
        return _pause(out, params, rng, budget)
    if defect == "idle_ends":
        if start is None:
            raise ValueError("idle_ends needs the pose at reset")
        return _idle_ends(out, params, rng, budget, start)
    if defect == "jitter_burst":
        present = [p for p in params["phases"] if any(s.phase == p for s in out)]
        if not present:
            raise ValueError(f"jitter_burst: the plan has none of the phases {params['phases']}")
        phase = present[int(rng.integers(len(present)))]
        _, a, b = next(s for s in spans(out) if s[0] == phase)
        return out, {"burst_phase": phase, KEY: [[a, b]]}
    if defect == "regrasp":
        miss = [(a, b) for phase, a, b in spans(out) if phase.startswith("miss_")]
        if not miss:
            raise ValueError("regrasp: the plan has no missed grasp")
        return out, {KEY: [[miss[0][0], miss[-1][1]]]}
    return out, {}


def _moves(segments: list[Segment], i: int) -> bool:
    return bool(np.any(segments[i].target != segments[i - 1].target))


def _pause(out: list[Segment], params: dict[str, Any], rng: np.random.Generator, budget: int
           ) -> tuple[list[Segment], dict[str, Any]]:
    """One held pose between two motions (not next to the plan's own settle or hold pauses,
    whose frames would be indistinguishable from it)."""
    where = [i for i in range(1, len(out) - 1) if _moves(out, i) and _moves(out, i + 1)]
    i = where[int(rng.integers(len(where)))]
    steps = min(int(rng.integers(params["steps"][0], params["steps"][1] + 1)), budget)
    if steps <= 0:
        return out, {KEY: []}
    a = sum(s.steps for s in out[: i + 1])
    out.insert(i + 1, Segment("pause", steps, out[i].target.copy()))
    return out, {"after_phase": out[i].phase, KEY: [[a, a + steps]]}


def _idle_ends(out: list[Segment], params: dict[str, Any], rng: np.random.Generator,
               budget: int, start: np.ndarray) -> tuple[list[Segment], dict[str, Any]]:
    ends = str(params["ends"][int(rng.integers(len(params["ends"])))])
    lo, hi = params["steps"]
    head = int(rng.integers(lo, hi + 1)) if ends in ("start", "both") else 0
    tail = int(rng.integers(lo, hi + 1)) if ends in ("end", "both") else 0
    head = min(head, budget // 2 if tail else budget)  # what the task's length leaves
    tail = min(tail, budget - head)
    if head:
        out.insert(0, Segment("idle_start", head, np.asarray(start, dtype=np.float64).copy()))
    if tail:
        out.append(Segment("idle_end", tail, out[-1].target.copy()))
    total = sum(s.steps for s in out)
    frames = ([[0, head]] if head else []) + ([[total - tail, total]] if tail else [])
    return out, {"idle_ends": ends, KEY: frames}


def ar1_noise(rng: np.random.Generator, shape: tuple[int, int], sigma: np.ndarray, c: float
              ) -> np.ndarray:
    """``n_t = c n_{t-1} + sqrt(1 - c^2) sigma w_t``, ``n_0 = sigma w_0``: stationary std sigma
    (a tremor, correlated from step to step, not white noise)."""
    white = rng.standard_normal(shape) * sigma
    noise = np.empty_like(white)
    noise[0] = white[0]
    for t in range(1, shape[0]):
        noise[t] = c * noise[t - 1] + np.sqrt(1.0 - c * c) * white[t]
    return noise


def burst_labels(actions: np.ndarray, params: dict[str, Any], rng: np.random.Generator,
                 frames: list[list[int]]) -> tuple[np.ndarray, dict[str, Any]]:
    """jitter_burst's recorded labels: the executed targets plus AR(1) noise on ``frames``
    only (grippers kept in [0, 1]); every other row is the executed target exactly."""
    sigma = np.full(actions.shape[1], float(params["std"]))
    sigma[[6, 13]] = float(params["gripper_std"])
    out = actions.copy()
    rms = []
    for a, b in frames:
        noise = ar1_noise(rng, (b - a, actions.shape[1]), sigma, float(params["correlation"]))
        out[a:b] += noise
        out[a:b, [6, 13]] = np.clip(out[a:b, [6, 13]], 0.0, 1.0)
        rms.append(noise[:, :6] ** 2)
    return out, {"noise_rms": float(np.sqrt(np.mean(np.concatenate(rms)))),
                 "labels_executed": False}
