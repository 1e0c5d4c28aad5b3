"""Curation inside a demonstration: the stretches of frames kept or removed, and frame weights.

A segment curation (``--granularity segment``) keeps a demo but removes its harmful stretches;
a weighted one (``--granularity weights``) gives every frame a weight in [0, 1] instead. Both
are written per demo as :class:`DemoFrames` into the curation result (``frames`` of a
``DemoResult``), and every reader of a result (our trainer, the finetuner, ``export``, the HTML
report) goes through this module, so the file's form is spelled out once.

Frames are the demo's samples, one per ``/action`` message (``Episode.timestamps_ns``); a
stretch is the half-open range ``[start, stop)`` and its time range the bag times of its first
and last frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

# Every demo's per-timestep local and cross contributions (the file beside a result): the
# influence engine makes them, so the class lives there; readers of a result take it here.
from athena_ros.influence.timesteps import Timesteps

__all__ = ["GRANULARITIES", "DemoFrames", "Stretch", "Timesteps", "check_cover", "frame_map",
           "stretch", "whole"]

GRANULARITIES = ("demo", "segment", "weights")


@dataclass(frozen=True)
class Stretch:
    """Frames ``[start, stop)`` of one demo, kept or removed, with their mean influence."""

    start: int
    stop: int
    kept: bool
    score: float = 0.0  # mean (smoothed) per-frame influence over the stretch
    start_ns: int = 0  # bag time of frame ``start``
    end_ns: int = 0  # bag time of frame ``stop - 1`` (the last frame, inclusive)

    @property
    def length(self) -> int:
        return self.stop - self.start


@dataclass
class DemoFrames:
    """How one demo is curated frame by frame: stretches covering ``[0, frames)`` in order,
    and for ``weights`` a weight in [0, 1] per frame (``None`` otherwise)."""

    episode_id: str
    frames: int
    stretches: list[Stretch]
    weights: list[float] | None = None
    notes: list[str] = field(default_factory=list)  # e.g. a stretch merged for the chunk

    def __post_init__(self) -> None:
        check_cover(self.stretches, self.frames, self.episode_id)
        if self.weights is not None:
            w = np.asarray(self.weights, dtype=np.float64)
            if w.shape != (self.frames,) or not np.isfinite(w).all() or (w < 0).any() \
                    or (w > 1).any():
                raise ValueError(f"{self.episode_id}: weights must be {self.frames} numbers in "
                                 "[0, 1]")

    def kept_mask(self) -> np.ndarray:
        """(frames,) bool: True for the frames of kept stretches."""
        mask = np.zeros(self.frames, dtype=bool)
        for s in self.stretches:
            mask[s.start:s.stop] = s.kept
        return mask

    def frame_weights(self) -> np.ndarray:
        """(frames,) float weights: the weights when given, else 1 on kept frames, 0 on removed."""
        if self.weights is not None:
            return np.asarray(self.weights, dtype=np.float64)
        return self.kept_mask().astype(np.float64)

    def kept(self) -> list[Stretch]:
        return [s for s in self.stretches if s.kept]

    def removed(self) -> list[Stretch]:
        return [s for s in self.stretches if not s.kept]

    def to_dict(self) -> dict[str, Any]:
        return {"episode_id": self.episode_id, "frames": self.frames,
                "stretches": [vars(s).copy() for s in self.stretches],
                "weights": None if self.weights is None else [float(w) for w in self.weights],
                "notes": list(self.notes)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DemoFrames:
        try:
            return cls(str(data["episode_id"]), int(data["frames"]),
                       [Stretch(int(s["start"]), int(s["stop"]), bool(s["kept"]),
                                float(s.get("score", 0.0)), int(s.get("start_ns", 0)),
                                int(s.get("end_ns", 0))) for s in data["stretches"]],
                       data.get("weights"), list(data.get("notes", [])))
        except (KeyError, TypeError) as exc:
            raise ValueError(f"malformed frame curation entry: {exc}") from None


def check_cover(stretches: Sequence[Stretch], frames: int, what: str = "demo") -> None:
    """Stretches must tile ``[0, frames)``: in order, non-empty, no gap, no overlap."""
    at = 0
    for s in stretches:
        if s.start != at or s.stop <= s.start:
            raise ValueError(f"{what}: stretches must tile [0, {frames}) in order; "
                             f"got [{s.start}, {s.stop}) at frame {at}")
        at = s.stop
    if at != frames:
        raise ValueError(f"{what}: stretches end at frame {at}, the demo has {frames}")


def whole(episode_id: str, frames: int, kept: bool, timestamps_ns: np.ndarray | None = None
          ) -> DemoFrames:
    """A demo kept or removed as a whole, as one stretch."""
    return DemoFrames(episode_id, frames, [stretch(0, frames, kept, 0.0, timestamps_ns)])


def stretch(start: int, stop: int, kept: bool, score: float,
            timestamps_ns: np.ndarray | None) -> Stretch:
    """A :class:`Stretch` with its time range read from the demo's frame times (0 without)."""
    if timestamps_ns is None or len(timestamps_ns) < stop:
        return Stretch(start, stop, kept, float(score))
    return Stretch(start, stop, kept, float(score), int(timestamps_ns[start]),
                   int(timestamps_ns[stop - 1]))


def frame_map(entries: Sequence[dict[str, Any]] | None) -> dict[str, DemoFrames]:
    """episode id -> :class:`DemoFrames` from a result's ``frames`` list (empty for ``demo``)."""
    out: dict[str, DemoFrames] = {}
    for entry in entries or []:
        frames = DemoFrames.from_dict(entry)
        out[frames.episode_id] = frames
    return out
