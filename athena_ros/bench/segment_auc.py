"""Frame-level location AUC: how well per-frame scores find the defective stretch of a demo.

For a demo with ground-truth defective frames (half-open ranges ``[start, stop)`` of its
sample index, ``defect_frames`` of the simulator's ground truth,
:mod:`athena_ros.sim.local_defects`) and one score per frame, lower meaning more harmful, the
demo's AUC is P(score of a defective frame < score of one of the demo's other frames), ties
counting 1/2: 1.0 when every defective frame scores below every other frame, 0.0 when above,
0.5 for a constant score (or chance).

Choices, and why:

- **Within each demo**, not pooled over demos: the question is *where* in a demo the harm
  is, given that the demo was picked. Pooling would mix in how demos differ from one another
  (a demo-level signal, which the whole-demo AUC of :mod:`athena_ros.bench.signal` measures),
  and a long demo would outweigh a short one.
- **Averaged per defect kind, then over kinds**: the kinds differ in how findable they are
  (a held pause versus a burst of label noise), and the pool's mix of kinds is a recipe's
  choice; each kind's mean is reported, and the overall figure is the mean of the kinds'
  means, so no kind counts more because the recipe planted more of it. The mean over demos
  is given too.
- A demo whose frames are all defective, or none, has no AUC (nothing to tell apart); it is
  listed under ``skipped``, not counted as 0.5.

The scores come from per-timestep influence (:class:`athena_ros.curation.stretches.
Timesteps`): by default a frame's local plus cross contribution, or any
``score(local, cross)``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any, Protocol

import numpy as np

Ranges = Sequence[Sequence[int]]
# athena_ros.sim.local_defects.KEY, spelled here so that the metric does not load the simulator
KEY = "defect_frames"


class PerFrame(Protocol):
    """What the metric reads of :class:`athena_ros.curation.stretches.Timesteps`."""

    ids: list[str]

    def of(self, episode_id: str) -> tuple[np.ndarray, np.ndarray]: ...


def frame_mask(n: int, ranges: Ranges) -> np.ndarray:
    """(n,) bool: the frames inside ``ranges``. Raises ValueError for a range outside
    ``[0, n)`` or empty (a truth that does not match the demo's frames is a bug, not noise)."""
    mask = np.zeros(n, dtype=bool)
    for r in ranges:
        a, b = (int(v) for v in r)
        if not 0 <= a < b <= n:
            raise ValueError(f"defective range [{a}, {b}) is not inside the demo's {n} frames")
        mask[a:b] = True
    return mask


def frame_auc(scores: Sequence[float], ranges: Ranges) -> float | None:
    """P(score of a frame in ``ranges`` < score of a frame outside), ties 1/2; None when
    every frame or none is defective."""
    s = np.asarray(scores, dtype=np.float64)
    if s.ndim != 1:
        raise ValueError(f"expected one score per frame, got shape {s.shape}")
    bad = frame_mask(len(s), ranges)
    if bad.all() or not bad.any():
        return None
    d, o = s[bad][:, None], s[~bad][None, :]
    return float(np.mean((d < o) + 0.5 * (d == o)))


def local_plus_cross(local: np.ndarray, cross: np.ndarray) -> np.ndarray:
    """A frame's whole contribution to its demo's score (S's local and cross parts)."""
    return np.asarray(local, dtype=np.float64) + np.asarray(cross, dtype=np.float64)


def location_auc(
    timesteps: PerFrame,
    truth: Mapping[str, Ranges],
    kinds: Mapping[str, str] | None = None,
    score: Callable[[np.ndarray, np.ndarray], np.ndarray] = local_plus_cross,
) -> dict[str, Any]:
    """The location AUC of every demo in ``truth`` (episode id -> defective ranges), by kind.

    ``kinds`` maps an id to its defect kind (default: one kind, ``"all"``). Returns
    ``per_demo`` (id -> AUC), ``per_kind`` (kind -> ``{"auc": mean, "demos": n}``), ``auc``
    (the mean of the kinds' means; None without any scored demo), ``demo_mean`` (the mean over
    demos), ``skipped`` (ids without an AUC: all or no frames defective) and ``missing`` (ids
    in ``truth`` that ``timesteps`` does not score).
    """
    scored = set(timesteps.ids)
    per_demo: dict[str, float] = {}
    skipped, missing = [], []
    for eid, ranges in truth.items():
        if eid not in scored:
            missing.append(eid)
            continue
        value = frame_auc(score(*timesteps.of(eid)), ranges)
        if value is None:
            skipped.append(eid)
        else:
            per_demo[eid] = value
    by_kind: dict[str, list[float]] = {}
    for eid, value in per_demo.items():
        by_kind.setdefault((kinds or {}).get(eid, "all"), []).append(value)
    per_kind = {k: {"auc": float(np.mean(v)), "demos": len(v)} for k, v in sorted(by_kind.items())}
    return {
        "per_demo": per_demo,
        "per_kind": per_kind,
        "auc": float(np.mean([v["auc"] for v in per_kind.values()])) if per_kind else None,
        "demo_mean": float(np.mean(list(per_demo.values()))) if per_demo else None,
        "skipped": skipped,
        "missing": missing,
    }


def truth_of(episodes: Iterable[Any]) -> tuple[dict[str, list[list[int]]], dict[str, str]]:
    """(id -> defective ranges, id -> defect kind) of the episodes whose simulator ground
    truth (``Episode.ground_truth``) records ``defect_frames``; the others are left out."""
    ranges: dict[str, list[list[int]]] = {}
    kinds: dict[str, str] = {}
    for e in episodes:
        gt = e.ground_truth
        if KEY in gt:
            ranges[e.episode_id] = [[int(a), int(b)] for a, b in gt[KEY]]
            kinds[e.episode_id] = str(gt.get("defect", "unknown"))
    return ranges, kinds
