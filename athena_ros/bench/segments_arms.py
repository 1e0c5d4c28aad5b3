"""The pieces of ``bench segments`` (issue 37, "Measure it") that need no simulator: per-frame
scores (the segmenter's influence utility and two trivial baselines), the location AUC of each,
the four training sets compared at one share of frames removed, and the paired table.

Per-frame scores, lower = more harmful (as :mod:`athena_ros.bench.segment_auc` reads them):

* ``athena``: the segmenter's own frame utility (:func:`athena_ros.curation.segment.
  frame_utility`, rule ``mii``, smoothed with its ``smooth`` window): what ``curate
  --granularity segment`` cuts on;
* ``athena_raw``: a frame's local + cross contribution, unsmoothed (the metric's default);
* ``jerk``: minus the frame's squared third difference of the actions (each dimension over
  its task's action scale, :func:`athena_ros.curation.smoothness.action_scale`), smoothed
  alike: a rough stretch scores low;
* ``deviation``: minus the distance of the frame's action (scaled alike) from the task's mean
  action at the same share of the demo's length, smoothed alike: an unusual stretch scores low.

The training sets (:func:`arm_results`), each a curation result dict that
:func:`athena_ros.curation.trim.selection` reads, all at the share ``rho`` of the frames:

* ``full``: every demo whole;
* ``segment``: the segment curation's kept stretches;
* ``weights``: the same frame utility weighted by :func:`athena_ros.curation.segment.weigh`
  (``sum(1 - w) / N = rho``);
* ``demo``: whole demos removed by the same demo scores (lowest first, over the dataset as
  :func:`athena_ros.curation.select.select` ranks), as many as bring the removed frames
  nearest ``rho N``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

ARMS = ("full", "segment", "weights", "demo")
SCORES = ("athena", "athena_raw", "jerk", "deviation")


class Frames:
    """A per-frame score per demo, read as :class:`athena_ros.bench.segment_auc.PerFrame`."""

    def __init__(self, scores: Mapping[str, np.ndarray]) -> None:
        self.ids = list(scores)
        self._scores = scores

    def of(self, episode_id: str) -> tuple[np.ndarray, np.ndarray]:
        s = np.asarray(self._scores[episode_id], dtype=np.float64)
        return s, np.zeros_like(s)


def baselines(actions: Mapping[str, np.ndarray], tasks: Mapping[str, str], window: int
              ) -> dict[str, dict[str, np.ndarray]]:
    """``{"jerk": id -> scores, "deviation": id -> scores}`` (module docstring)."""
    from athena_ros.curation.segment import smooth
    from athena_ros.curation.smoothness import action_scale

    jerk, dev = {}, {}
    for task in sorted(set(tasks.values())):
        ids = [e for e in actions if tasks[e] == task]
        scale = action_scale([actions[e] for e in ids])
        scaled = {e: np.asarray(actions[e], dtype=np.float64) / scale for e in ids}
        grid = np.linspace(0.0, 1.0, 101)
        mean = np.mean([_resample(scaled[e], grid) for e in ids], axis=0)
        for e in ids:
            a = scaled[e]
            d3 = np.diff(a, n=3, axis=0) if len(a) > 3 else np.zeros((0, a.shape[1]))
            per = np.zeros(len(a))
            per[1:1 + len(d3)] = np.sum(d3**2, axis=1)  # the 4-frame window starting at t-1
            jerk[e] = -smooth(per, window)
            at = np.arange(len(a)) / max(len(a) - 1, 1)
            ref = np.stack([np.interp(at, grid, mean[:, k]) for k in range(a.shape[1])], 1)
            dev[e] = -smooth(np.linalg.norm(a - ref, axis=1), window)
    return {"jerk": jerk, "deviation": dev}


def _resample(a: np.ndarray, grid: np.ndarray) -> np.ndarray:
    at = np.arange(len(a)) / max(len(a) - 1, 1)
    return np.stack([np.interp(grid, at, a[:, k]) for k in range(a.shape[1])], 1)


def frame_scores(timesteps: Any, ids: Sequence[str], smooth_frames: int,
                 actions: Mapping[str, np.ndarray], tasks: Mapping[str, str]
                 ) -> dict[str, dict[str, np.ndarray]]:
    """Score name (:data:`SCORES`) -> demo id -> per-frame score, lower = more harmful."""
    from athena_ros.curation.segment import frame_utility, smooth

    utility = frame_utility(timesteps, list(ids), "mii")
    out = {"athena": {e: smooth(u, smooth_frames) for e, u in utility.items()},
           "athena_raw": {e: np.sum(timesteps.of(e), axis=0) for e in ids}}
    return {**out, **baselines({e: actions[e] for e in ids}, tasks, smooth_frames)}


def location(scores: Mapping[str, Mapping[str, np.ndarray]], truth: Mapping[str, Any],
             kinds: Mapping[str, str]) -> dict[str, dict[str, Any]]:
    """Score name -> the location AUC (mean of the kinds' means, per kind, per demo)."""
    from .segment_auc import location_auc

    out = {}
    for name, per in scores.items():
        got = location_auc(Frames(per), truth, kinds, score=lambda local, cross: local)
        out[name] = {k: got[k] for k in ("auc", "demo_mean", "per_kind", "per_demo", "skipped",
                                         "missing")}
    return out


def demo_removal(result: Mapping[str, Any], lengths: Mapping[str, int], ratio: float
                 ) -> dict[str, Any]:
    """The whole-demo result at the frame share ``ratio``: the lowest-scored demos removed
    until the removed frames are nearest ``floor(ratio N + 1/2)`` (ties: fewer removed)."""
    from athena_ros.curation.segment import n_removed

    demos = result["demos"]
    target = n_removed(sum(lengths[d["episode_id"]] for d in demos), ratio)
    order = sorted(demos, key=lambda d: (float(d["score"]), d["episode_id"]))
    removed, total = set(), 0
    for d in order:
        n = lengths[d["episode_id"]]
        if abs(total + n - target) >= abs(total - target):
            break
        removed.add(d["episode_id"])
        total += n
    return {**result, "granularity": "demo", "frames": [], "ratio": float(ratio),
            "demos": [{**d, "kept": d["episode_id"] not in removed} for d in demos]}


def weights_result(result: Mapping[str, Any], utility: Mapping[str, np.ndarray],
                   ratio: float, params: Any) -> dict[str, Any]:
    """The weights result of the same frame utility at ``ratio`` (``sum(1 - w) / N``)."""
    from athena_ros.curation.segment import weigh

    frames = weigh(utility, ratio, params)
    return {**result, "granularity": "weights", "ratio": float(ratio),
            "frames": [frames[d["episode_id"]].to_dict() for d in result["demos"]],
            "demos": [{**d, "kept": bool(frames[d["episode_id"]].frame_weights().max() > 0)}
                      for d in result["demos"]]}


def segment_result(result: Mapping[str, Any], utility: Mapping[str, np.ndarray],
                   ratio: float, params: Any, timestamps: Mapping[str, Any]) -> dict[str, Any]:
    """The segment result of the same frame utility at ``ratio`` (``curate``'s own
    :func:`athena_ros.curation.segment.segment`; ``params.min_length``: at least the chunk)."""
    from athena_ros.curation.segment import segment

    frames = segment(utility, ratio, params, timestamps)
    return {**result, "granularity": "segment", "ratio": float(ratio),
            "frames": [frames[d["episode_id"]].to_dict() for d in result["demos"]],
            "demos": [{**d, "kept": bool(frames[d["episode_id"]].kept())}
                      for d in result["demos"]]}


def arm_results(curated: Mapping[str, Any], utility: Mapping[str, np.ndarray],
                lengths: Mapping[str, int], params: Any, ratio: float,
                timestamps: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """Arm name (:data:`ARMS`) -> its curation result dict at ``ratio`` (module docstring),
    from a curation's demo scores and frame utility (its own ratio does not matter)."""
    full = {**curated, "granularity": "demo", "frames": [],
            "demos": [{**d, "kept": True} for d in curated["demos"]]}
    return {"full": full,
            "segment": segment_result(curated, utility, ratio, params, timestamps),
            "weights": weights_result(curated, utility, ratio, params),
            "demo": demo_removal(curated, lengths, ratio)}


def removed_share(result: Mapping[str, Any], lengths: Mapping[str, int]) -> float:
    """The share of frames (of frame weight) a result takes away."""
    from athena_ros.curation.stretches import frame_map

    frames = frame_map(result.get("frames"))
    total = taken = 0.0
    for d in result["demos"]:
        n = lengths[d["episode_id"]]
        total += n
        f = frames.get(d["episode_id"])
        taken += float((1 - f.frame_weights()).sum()) if f else (0.0 if d["kept"] else n)
    return taken / total if total else 0.0


def paired_table(evals: Mapping[int, Mapping[str, float]]) -> dict[str, Any]:
    """Per arm the mean success over seeds and its seed interval; each arm's paired difference
    to ``full`` and ``demo``; and the target segment - demo >= 0.03 with its interval above 0."""
    from .quality_stats import paired_difference, seed_interval

    per_arm = {a: {s: v[a] for s, v in evals.items() if a in v} for a in ARMS}
    table: dict[str, Any] = {"arms": {}, "paired": {}}
    for a, vals in per_arm.items():
        if vals:
            table["arms"][a] = {"mean": float(np.mean(list(vals.values()))),
                                "interval": seed_interval(list(vals.values())),
                                "per_seed": dict(vals)}
    for a, b in (("segment", "demo"), ("segment", "full"), ("weights", "demo"),
                 ("weights", "full"), ("demo", "full"), ("segment", "weights")):
        table["paired"][f"{a} - {b}"] = paired_difference(per_arm[a], per_arm[b])
    d = table["paired"]["segment - demo"]
    table["target"] = None if not d or d.get("t95") is None else {
        "mean": d["mean"], "t95": d["t95"], "seeds": d["seeds"],
        "met": bool(d["mean"] >= 0.03 and d["t95"][0] > 0)}
    return table
