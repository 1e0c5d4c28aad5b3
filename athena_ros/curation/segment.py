"""The segmenter: per-frame influence -> stretches kept or removed, or frame weights (issue 37).

**Frame utility.** Eq. 2's demo score is the mean over its samples of each sample's
influence (:mod:`athena_ros.influence.timesteps`); frame ``t`` of demo ``i`` carries
``H_i * local_t`` and ``H_i * cross_t`` (its own sample's influence, not its share of the demo's
mean, so that frames of demos of different lengths compare). As Prop. 4.1 makes the local and
cross terms scale-free by ranking them, each term is divided by its root mean square over every
frame of the dataset before they are added (:func:`frame_utility`): ``mii`` adds both (one task:
local alone), ``local`` (CUPID-style) takes local alone, ``global`` (Eq. 2 over all rollouts)
their sum. Lower is more harmful.

**Smoothing** (``smooth``): a centred moving average over that many frames (shorter at the
demo's ends), so one noisy frame neither starts nor ends a stretch.

**Segment** (:func:`segment`): rho is the share of frames removed across the dataset,
``K = floor(rho N + 1/2)`` of the N frames. The frames lowest in smoothed utility are marked,
then each demo is cleaned: a kept gap of fewer than ``merge_gap`` frames between two removed
stretches is removed too, and a stretch (kept or removed) shorter than ``min_length`` (at least
the policy's chunk: an exported episode is never shorter than it) is merged into its
neighbours, the shortest first, with a note. The number of marked frames is bisected so that
the cleaned total is nearest K, and the stretches' ends are then moved one frame at a time
(the lowest kept frame beside a removed stretch joins it, or the highest removed frame at a
removed stretch's end leaves it, never making a stretch shorter than ``min_length``) until K
frames are removed. Only where no such move exists does the count stay off K, by less than
``min_length``, with a note.

**Weights** (:func:`weigh`): ``w_t = 1 - clip((tau - u_t) / ramp, 0, 1)`` of the smoothed
utility ``u_t``, a monotone map (the lowest frames get 0, those above ``tau`` get 1, a linear
ramp of width ``weight_ramp`` between), with ``tau`` solved so that
``sum_t (1 - w_t) / N = rho`` exactly (up to float rounding).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from athena_ros.curation.methods.registry import check_ratio
from athena_ros.curation.stretches import DemoFrames, Timesteps, stretch
from athena_ros.curation.usable import CurationError

if TYPE_CHECKING:
    from athena_ros.curation.scoring import Scored

FRAME_RULES = ("mii", "global", "local")


@dataclass(frozen=True)
class SegmentParams:
    """The segmenter's documented parameters (module docstring)."""

    smooth: int = 5  # moving-average window in frames (1: no smoothing)
    min_length: int = 1  # shortest stretch, kept or removed, in frames (>= the policy's chunk)
    merge_gap: int = 0  # kept gaps shorter than this between removed stretches are removed
    weight_ramp: float = 1.0  # weights: width of the ramp from 1 to 0, in frame-utility units

    def __post_init__(self) -> None:
        if self.smooth < 1 or self.min_length < 1 or self.merge_gap < 0 or \
                not self.weight_ramp > 0:
            raise ValueError(f"segment parameters need smooth >= 1, min_length >= 1, merge_gap "
                             f">= 0 and weight_ramp > 0, got {self}")


def frame_utility(timesteps: Timesteps, ids: Sequence[str], rule: str
                  ) -> dict[str, np.ndarray]:
    """demo id -> per-frame utility (module docstring) of the demos ``ids`` by ``rule``
    (:data:`FRAME_RULES`: the demo score's ``mii.method``)."""
    if rule not in FRAME_RULES:
        raise ValueError(f"frame rule {rule!r}: expected one of {FRAME_RULES}")
    terms = []
    for eid in ids:
        local, cross = timesteps.of(eid)
        terms.append(len(local) * np.stack([local, cross]))  # the frame's own influence
    both = np.concatenate(terms, axis=1) if terms else np.zeros((2, 0))
    if rule == "global":
        weights = np.array([1.0, 1.0]) / _rms(both[0] + both[1])
    elif rule == "local":
        weights = np.array([1.0 / _rms(both[0]), 0.0])
    else:
        weights = np.array([1.0 / _rms(both[0]), 1.0 / _rms(both[1])])
    weights[~np.isfinite(weights)] = 0.0  # a term that is zero everywhere (one task) adds 0
    return {eid: weights @ t for eid, t in zip(ids, terms, strict=True)}


def _rms(x: np.ndarray) -> float:
    value = float(np.sqrt(np.mean(x**2))) if x.size else 0.0
    return value if value > 0 else math.inf


def smooth(x: np.ndarray, window: int) -> np.ndarray:
    """Centred moving average over ``window`` frames; at the ends over the frames there are."""
    x = np.asarray(x, dtype=np.float64)
    if window <= 1 or len(x) == 0:
        return x.copy()
    before, after = (window - 1) // 2, window // 2
    csum = np.concatenate([[0.0], np.cumsum(x)])
    t = np.arange(len(x))
    lo, hi = np.maximum(t - before, 0), np.minimum(t + after + 1, len(x))
    return (csum[hi] - csum[lo]) / (hi - lo)


def n_removed(frames: int, ratio: float) -> int:
    """``floor(rho N + 1/2)``: the frames a segment curation removes (``select``'s rounding)."""
    check_ratio(ratio)
    return math.floor(ratio * frames + 0.5)


Run = list  # [start, stop, removed]


def _runs(mask: np.ndarray) -> list[Run]:
    """Maximal runs ``[start, stop, removed]`` of a removal mask, in order."""
    if len(mask) == 0:
        return []
    cuts = np.flatnonzero(np.diff(mask.astype(np.int8))) + 1
    bounds = [0, *cuts.tolist(), len(mask)]
    return [[a, b, bool(mask[a])] for a, b in zip(bounds[:-1], bounds[1:], strict=True)]


def _clean(mask: np.ndarray, p: SegmentParams, notes: list[str] | None = None) -> np.ndarray:
    """``mask`` with short gaps merged and no stretch shorter than ``p.min_length``."""
    h = len(mask)
    out = mask.copy()
    if h < p.min_length:  # the whole demo is shorter than a stretch may be: one stretch
        removed = 2 * int(mask.sum()) > h
        if notes is not None and 0 < mask.sum() < h:
            notes.append(f"the demo's {h} frames are fewer than the minimum stretch "
                         f"({p.min_length}): {'removed' if removed else 'kept'} whole")
        out[:] = removed
        return out
    gaps = [(a, b) for a, b, removed in _runs(out)
            if not removed and 0 < a and b < h and b - a < p.merge_gap]
    for a, b in gaps:
        out[a:b] = True
    if gaps and notes is not None:
        notes.append(f"kept gap{'s' if len(gaps) > 1 else ''} {_spans(gaps)} shorter than "
                     f"merge_gap {p.merge_gap}: removed with the stretches beside")
    runs = _runs(out)
    merged: dict[bool, list[tuple[int, int]]] = {True: [], False: []}  # by kind: was removed
    while len(runs) > 1:
        q = min(range(len(runs)), key=lambda i: (runs[i][1] - runs[i][0], runs[i][0]))
        a, b, removed = runs[q]
        if b - a >= p.min_length:
            break
        lo, hi = max(q - 1, 0), min(q + 1, len(runs) - 1)
        runs[lo:hi + 1] = [[runs[lo][0], runs[hi][1], not removed]]  # joins its neighbours
        merged[removed].append((a, b))
    for a, b, removed in runs:
        out[a:b] = removed
    if notes is not None:
        for removed, spans in merged.items():
            if spans:
                notes.append(_merge_note(spans, removed, p.min_length))
    return out


def _merge_note(spans: list[tuple[int, int]], removed: bool, min_length: int) -> str:
    """One note for the stretches of one kind merged into their neighbours."""
    kind, now = ("removed", "kept") if removed else ("kept", "removed")
    return (f"{kind} stretch{'es' if len(spans) > 1 else ''} {_spans(spans)} shorter than the "
            f"minimum {min_length} frames: {now} with the frames beside")


def _spans(spans: list[tuple[int, int]], show: int = 6) -> str:
    """``[a, b), [c, d)``: the first ``show`` frame ranges, then how many in all."""
    listed = ", ".join(f"[{a}, {b})" for a, b in sorted(spans)[:show])
    return listed + (f", ... ({len(spans)} in all)" if len(spans) > show else "")


def _marked(order: np.ndarray, k: int, sizes: Sequence[int], p: SegmentParams
            ) -> list[np.ndarray]:
    """Per demo, the cleaned mask of the ``k`` lowest frames of the dataset."""
    flat = np.zeros(int(sum(sizes)), dtype=bool)
    flat[order[:k]] = True
    bounds = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
    return [_clean(flat[a:b], p) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]


def segment(utilities: Mapping[str, np.ndarray], ratio: float, params: SegmentParams,
            timestamps: Mapping[str, np.ndarray | None] | None = None,
            warnings: list[str] | None = None) -> dict[str, DemoFrames]:
    """demo id -> :class:`DemoFrames` of a segment curation at ``ratio`` (module docstring);
    ``timestamps``: each demo's frame times (``Episode.timestamps_ns``) for the stretches'
    time ranges; a count that could not reach rho is said in ``warnings``."""
    ids = sorted(utilities)
    z = [smooth(utilities[e], params.smooth) for e in ids]
    sizes = [len(x) for x in z]
    n = int(sum(sizes))
    target = n_removed(n, ratio)
    order = np.argsort(np.concatenate(z) if z else np.zeros(0), kind="stable")

    def removed(k: int) -> int:
        return sum(int(m.sum()) for m in _marked(order, k, sizes, params))

    lo, hi = 0, n  # smallest k whose cleaned count reaches the target
    while lo < hi:
        mid = (lo + hi) // 2
        lo, hi = (mid + 1, hi) if removed(mid) < target else (lo, mid)
    k = lo if lo == 0 or abs(removed(lo) - target) <= abs(removed(lo - 1) - target) \
        else lo - 1
    notes: list[list[str]] = [[] for _ in ids]
    flat = np.zeros(n, dtype=bool)
    flat[order[:k]] = True
    bounds = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
    masks = [_clean(flat[a:b], params, notes[d]) for d, (a, b) in
             enumerate(zip(bounds[:-1], bounds[1:], strict=True))]
    short = _adjust(masks, z, target, params.min_length)
    if short and warnings is not None:
        warnings.append(f"segment: {target - short} frames removed where rho asks for {target} "
                        f"of {n}: no stretch could move by one frame without becoming shorter "
                        f"than the minimum {params.min_length}")
    times = timestamps or {}
    out = {}
    for d, eid in enumerate(ids):
        stretches = [stretch(a, b, not rem, float(z[d][a:b].mean()), times.get(eid))
                     for a, b, rem in _runs(masks[d])]
        out[eid] = DemoFrames(eid, sizes[d], stretches, None, notes[d])
    return out


def _adjust(masks: list[np.ndarray], z: list[np.ndarray], target: int, min_length: int) -> int:
    """Move stretch ends one frame at a time (in place) until ``target`` frames are removed;
    what is left of the difference (target - removed) when no move is possible."""
    have = sum(int(m.sum()) for m in masks)
    while have != target:
        move = _best_move(masks, z, min_length, grow=have < target)
        if move is None:
            break
        d, t = move
        masks[d][t] = have < target
        have += 1 if have < target else -1
    return target - have


def _best_move(masks: list[np.ndarray], z: list[np.ndarray], min_length: int, grow: bool
               ) -> tuple[int, int] | None:
    """(demo, frame) to flip: growing, the lowest kept frame beside a removed stretch whose
    kept stretch stays >= ``min_length`` (or vanishes); shrinking, the highest frame at an end
    of a removed stretch longer than ``min_length`` that a kept neighbour absorbs (or any end
    with ``min_length`` 1)."""
    best, where = None, None
    for d, mask in enumerate(masks):
        runs, h = _runs(mask), len(mask)
        for q, (a, b, removed) in enumerate(runs):
            if grow and not removed:
                may_shrink = b - a - 1 >= min_length or b - a == 1  # or it vanishes
                for t, beside in ((a, q > 0), (b - 1, q + 1 < len(runs))):
                    if beside and may_shrink:
                        cand = (z[d][t], d, t)
                        best, where = (cand, (d, t)) if best is None or cand < best \
                            else (best, where)
            elif not grow and removed and b - a > min_length:
                for t, inner in ((a, a > 0), (b - 1, b < h)):
                    if inner or min_length == 1:
                        cand = (-z[d][t], d, t)
                        best, where = (cand, (d, t)) if best is None or cand < best \
                            else (best, where)
    return where


def weigh(utilities: Mapping[str, np.ndarray], ratio: float, params: SegmentParams,
          timestamps: Mapping[str, np.ndarray | None] | None = None
          ) -> dict[str, DemoFrames]:
    """demo id -> :class:`DemoFrames` with a weight in [0, 1] per frame, ``sum(1 - w) / N =
    ratio`` (module docstring); each demo is one stretch, kept unless every weight is 0."""
    check_ratio(ratio)
    ids = sorted(utilities)
    z = [smooth(utilities[e], params.smooth) for e in ids]
    flat = np.concatenate(z) if z else np.zeros(0)
    ramp, goal = params.weight_ramp, ratio * len(flat)

    def taken(tau: float) -> np.ndarray:
        return np.clip((tau - flat) / ramp, 0.0, 1.0)

    tau = -math.inf
    if goal > 0:
        lo, hi = float(flat.min()), float(flat.max()) + ramp  # taken: 0 at lo, N at hi
        for _ in range(200):  # bisection to float precision: taken is monotone, continuous
            mid = 0.5 * (lo + hi)
            if mid in (lo, hi):
                break
            lo, hi = (mid, hi) if taken(mid).sum() < goal else (lo, mid)
        tau = hi
    times = timestamps or {}
    out = {}
    for eid, u in zip(ids, z, strict=True):
        w = 1.0 - np.clip((tau - u) / ramp, 0.0, 1.0)
        s = stretch(0, len(u), bool(w.max() > 0) if len(u) else True,
                    float(u.mean()) if len(u) else 0.0, times.get(eid))
        out[eid] = DemoFrames(eid, len(u), [s], w.tolist(), [])
    return out


def curate_frames(scored: Scored, granularity: str, ratio: float, params: SegmentParams,
                  chunk: int | None) -> tuple[dict[str, DemoFrames], list[str]]:
    """The ``segment`` or ``weights`` curation of an influence scorer's demos: demo id ->
    :class:`DemoFrames`, and warnings. Stretches are at least the policy's ``chunk`` long
    (``params.min_length`` when longer; a shorter one given is raised to it, with a warning).
    Refused (:class:`CurationError`) when the scorer gave no per-timestep influence or a
    demo's contributions are not one per frame (a plug-in whose samples are not its frames)."""
    if scored.timesteps is None:
        raise CurationError(f"granularity {granularity} needs per-timestep influence; the "
                            "method's scorer gave none")
    warnings: list[str] = []
    if chunk is None:
        warnings.append(f"the policy does not tell its action chunk: stretches are at least "
                        f"{params.min_length} frames (min_stretch)")
    elif params.min_length < chunk:
        if params.min_length > 1:
            warnings.append(f"min_stretch {params.min_length} is below the policy's chunk "
                            f"({chunk} frames): stretches are at least {chunk} frames")
        params = dataclasses.replace(params, min_length=chunk)
    for d in scored.demos:
        have = len(scored.timesteps.of(d.episode_id)[0])
        if have != d.length:
            raise CurationError(
                f"{d.path}: {have} per-timestep contributions for {d.length} frames (the "
                "policy's samples are not the demo's frames); curate with --granularity demo")
    ids = [d.episode_id for d in scored.demos]
    utilities = frame_utility(scored.timesteps, ids, scored.frame_rule)
    times = {d.episode_id: d.timestamps_ns for d in scored.demos}
    if granularity == "segment":
        return segment(utilities, ratio, params, times, warnings), warnings
    if granularity == "weights":
        return weigh(utilities, ratio, params, times), warnings
    raise CurationError(f"granularity {granularity!r} is not a curation inside demos")
