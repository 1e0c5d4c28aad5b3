"""Defect injectors that make scripted demonstrations look like a real operator's.

Each defect edits one stage of the expert and records what it did as ground truth:

- ``jitter``: a badly calibrated, noisy leader arm. The recorded action labels are the leader's
  joint readings: the executed targets plus a constant calibration offset of the station (the
  same joint offsets, up to a per-episode scale, in every jitter demo of a task, so they do not
  average out) plus AR(1) encoder/tremor noise. The operator steers the follower by eye, so the
  follower executes the clean targets: states are clean, the episode succeeds, and only the
  labels are wrong (a policy that imitates them misses its grasps).
- ``hesitation``: the operator stops mid-motion a few times and moves some segments slowly;
  the task still succeeds, the episode is just longer.
- ``sloppy``: a careless grasp from a consistent depth misjudgment: the gripper closes off the
  cube, 2-4 cm along the same horizontal direction of the task's camera view in every sloppy
  demo (a small per-episode spread) and somewhat too high, then the motion goes on as if the
  cube were held. Sometimes it still works.
- ``mode_mix``: the task's other valid strategy (grasp rotated 90 degrees with a higher
  approach; for the handover, another meeting point), the multi-peak case.
- ``blind``: the operator moves from memory, not from what they see: every motion goes to
  where the cube usually is (the centre of the task's cube range, a small per-episode spread),
  not where it is, and goes on as if the cube were held. Smooth, plausible actions at the
  normal length -- they look like a clean demo of a cube at the centre -- that teach the
  policy to ignore the cube's pose; the episode fails unless the cube happens to lie there.
  With ``range_fraction`` the remembered point is anywhere in (that fraction of) the cube
  range, so the actions are distributed like the clean demos' and only a rollout (or the
  cube's observed pose) tells them apart.
- ``drop``: the operator lets go too early: the holding gripper opens during the motion after
  the grasp (the lift, or the carry of the handover), so the cube falls and the episode fails.

The kinds local in time (``pause``, ``jitter_burst``, ``regrasp``, ``idle_ends``) are in
:mod:`athena_ros.sim.local_defects`; they record their defective frames as ground truth.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from athena_ros.sim import local_defects
from athena_ros.sim.experts import OPEN, PlanOptions, Segment
from athena_ros.sim.local_defects import LOCAL_DEFECTS, ar1_noise
from athena_ros.sim.tasks import TaskSpec

GRIPPERS = (6, 13)  # action dims of the left and right gripper

# new kinds are appended: a defect's index seeds its episodes' random draws
DEFECTS = ("clean", "jitter", "hesitation", "sloppy", "mode_mix", "blind", "drop",
           *LOCAL_DEFECTS)


def check_defect(defect: str) -> None:
    if defect not in DEFECTS:
        raise ValueError(f"unknown defect {defect!r}; known: {list(DEFECTS)}")


def effective_params(defect: str, params: dict[str, Any]) -> dict[str, Any]:
    """The strengths a defect runs with: a local kind's defaults under ``params``; the
    other kinds' ``params`` as given (they have no defaults)."""
    return local_defects.with_defaults(defect, params) if defect in LOCAL_DEFECTS else params


def plan_options(
    defect: str, params: dict[str, Any], rng: np.random.Generator,
    task: TaskSpec | None = None,
) -> tuple[PlanOptions, dict[str, Any]]:
    """Planner options for ``defect`` and the ground truth they imply. ``task`` is needed
    where a strength is relative to the task's cube range (blind's ``range_fraction``)."""
    check_defect(defect)
    if defect in LOCAL_DEFECTS:
        return local_defects.plan_options(defect, params, rng)
    if defect == "sloppy":
        radius = rng.uniform(*params["offset"])
        spread = np.deg2rad(float(params.get("direction_spread_deg", 180.0)))
        angle = np.deg2rad(float(params.get("direction_deg", 0.0))) + rng.uniform(-spread, spread)
        height = rng.uniform(*params["height"])
        offset = np.array([radius * np.cos(angle), radius * np.sin(angle), height])
        return PlanOptions(grasp_offset=offset), {"grasp_offset": offset.round(5).tolist()}
    if defect == "mode_mix":
        return PlanOptions(mode=1), {"mode": 1}
    if defect == "blind":
        if "range_fraction" in params:  # anywhere in (a fraction of) the task's cube range
            if task is None:
                raise ValueError("blind with range_fraction needs the task's cube range")
            half = np.array([np.ptp(task.cube_x), np.ptp(task.cube_y)]) / 2
            f = float(params["range_fraction"])
            where = rng.uniform(-f, f, size=2) * half
        else:
            spread = float(params.get("spread", 0.0))
            where = rng.uniform(-spread, spread, size=2)
        return PlanOptions(blind=True, blind_offset=where), {
            "memorized_offset": where.round(5).tolist()}
    return PlanOptions(), {}


def edit_segments(
    defect: str,
    segments: list[Segment],
    params: dict[str, Any],
    rng: np.random.Generator,
    max_steps: int,
    start: np.ndarray | None = None,
) -> tuple[list[Segment], dict[str, Any]]:
    """Hesitation: pauses after random segments and slowed segments, within ``max_steps``;
    drop: the holding gripper opens from the first motion after the grasp on; the local
    kinds: :func:`athena_ros.sim.local_defects.edit_segments` (``start``: the pose at reset)."""
    if defect in LOCAL_DEFECTS:
        return local_defects.edit_segments(defect, segments, params, rng, max_steps, start)
    if defect == "drop":
        return _drop(segments)
    if defect != "hesitation":
        return segments, {}
    out = [Segment(s.phase, s.steps, s.target) for s in segments]
    slowed = sorted(
        int(i) for i in rng.choice(len(out), size=int(params["slowed_segments"]), replace=False)
    )
    for i in slowed:
        out[i].steps = round(out[i].steps * float(params["slow_factor"]))
    n_pauses = int(rng.integers(params["pauses"][0], params["pauses"][1] + 1))
    where = sorted(int(i) for i in rng.choice(len(out) - 1, size=n_pauses, replace=False))
    budget = max_steps - sum(s.steps for s in out)
    pauses = []
    for i in reversed(where):
        steps = min(int(rng.integers(params["pause_steps"][0], params["pause_steps"][1] + 1)),
                    budget)
        if steps <= 0:
            break
        budget -= steps
        out.insert(i + 1, Segment("pause", steps, out[i].target.copy()))
        pauses.append({"after_phase": segments[i].phase, "steps": steps})
    return out, {"pauses": pauses[::-1], "slowed_phases": [segments[i].phase for i in slowed]}


def _drop(segments: list[Segment]) -> tuple[list[Segment], dict[str, Any]]:
    """Open every gripper that is closed at the end of the first ``settle`` pause (the one
    holding the cube) over the next segment, and keep it open."""
    out = [Segment(s.phase, s.steps, s.target.copy()) for s in segments]
    settle = next(i for i, s in enumerate(out) if s.phase == "settle")
    held = [d for d in GRIPPERS if out[settle].target[d] < 0.5]
    for seg in out[settle + 1:]:
        seg.target[held] = OPEN
    return out, {"released_during": out[settle + 1].phase}


def edit_actions(
    defect: str, actions: np.ndarray, params: dict[str, Any], rng: np.random.Generator
) -> tuple[np.ndarray, dict[str, Any]]:
    """The targets the robot executes. No defect perturbs them at present (jitter is in the
    recorded labels only, :func:`edit_labels`); kept as the hook for executed perturbations."""
    return actions, {}


def edit_labels(
    defect: str, actions: np.ndarray, params: dict[str, Any], rng: np.random.Generator,
    frames: list[list[int]] | None = None,
) -> tuple[np.ndarray, dict[str, Any]]:
    """The recorded action labels for executed targets ``actions``.

    Jitter: ``a_t + s b + n_t``: ``b`` the station's calibration offset (``offset``, rad per
    arm joint, both arms; ``s`` uniform in ``offset_scale``), ``n_t = c n_{t-1} +
    sqrt(1 - c^2) sigma w_t`` (stationary std sigma per joint; grippers use ``gripper_std`` and
    stay in [0, 1]). jitter_burst: the same noise on its ``frames`` only
    (:func:`athena_ros.sim.local_defects.burst_labels`).
    """
    if defect == "jitter_burst":
        return local_defects.burst_labels(actions, params, rng, frames or [])
    if defect != "jitter":
        return actions, {}
    sigma = np.full(14, float(params["std"]))
    sigma[[6, 13]] = float(params["gripper_std"])
    noise = ar1_noise(rng, actions.shape, sigma, float(params["correlation"]))
    arm_offset = np.asarray(params.get("offset", [0.0] * 6), dtype=np.float64)
    scale = float(rng.uniform(*params.get("offset_scale", [1.0, 1.0])))
    offset = np.concatenate([arm_offset, [0.0], arm_offset, [0.0]]) * scale
    out = actions + offset + noise
    out[:, [6, 13]] = np.clip(out[:, [6, 13]], 0.0, 1.0)
    return out, {
        "noise_rms": float(np.sqrt(np.mean(noise[:, :6] ** 2))),
        "label_offset": offset.round(5).tolist(),
        "labels_executed": False,
    }
