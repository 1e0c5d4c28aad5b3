"""A curation inside demonstrations applied to the episodes read: what our trainer trains on
(``athena-ros train --curation``, the finetuner) and what ``export`` writes.

A result (``CurationOutcome.to_dict()``) keeps demos whole (``demos[*].kept``) and, for the
``segment`` and ``weights`` granularities, lists each scored demo's stretches and weights in
``frames`` (:mod:`athena_ros.curation.stretches`). Both readers follow one rule:

* a demo listed in ``frames`` is used through its kept stretches only (none kept: not at
  all), whatever its ``kept``; a demo not listed is used whole when kept (``demo`` results
  list none, so they behave as before);
* each kept stretch is a piece of its own: trained as an episode of its own (chunks never
  cross a removed stretch's cut) and exported as a new episode ``<id>_s<k>``, k counting the
  demo's kept stretches from 0 (before any is dropped, so ids do not depend on the chunk);
* a kept stretch shorter than ``min_frames`` (the policy's chunk, H) is dropped, with a note:
  an exported episode is never shorter than the chunk, and training in place gives the same
  samples as training on the export;
* frame ``t`` is sample ``t`` of the episode as the curation read it. Read again, a stretch
  is found by its bag times when the result gives them (another reading may trim a different
  number of edge samples, e.g. with cameras), else by index, which needs the same length;
  anything else is refused (``ValueError``): the frames would point at other samples.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from athena_ros.curation.stretches import GRANULARITIES, DemoFrames, frame_map
from athena_ros.episodes import facts as F
from athena_ros.episodes.ids import InvalidNameError, validate_name

log = logging.getLogger(__name__)

#: custom_data keys of an exported stretch: the source episode and the range it was cut from.
KEY_SOURCE_ID, KEY_SOURCE_RANGE = F.KEY_SOURCE_EPISODE_ID, F.KEY_SOURCE_RANGE


@dataclass(frozen=True)
class Piece:
    """One kept stretch of a demo, as trained on and exported: frames ``[start, stop)`` of
    the curation's reading, their bag times (``end_ns``: the last frame's; both 0 when the
    result gives none) and weights (None: all 1)."""

    source_id: str
    k: int  # index among the demo's kept stretches
    start: int
    stop: int
    start_ns: int
    end_ns: int
    frames: int  # the demo's length in the curation's reading
    score: float = 0.0
    weights: np.ndarray | None = None

    @property
    def length(self) -> int:
        return self.stop - self.start

    @property
    def whole(self) -> bool:
        """The piece is the whole demo (it exports as the demo itself, under its own id)."""
        return self.start == 0 and self.stop == self.frames

    @property
    def timed(self) -> bool:
        return self.end_ns > self.start_ns or (self.length == 1 and self.end_ns > 0)

    @property
    def episode_id(self) -> str:
        """The exported episode's id: the source's for a whole piece, else ``<id>_s<k>``."""
        if self.whole:
            return self.source_id
        try:
            return validate_name(f"{self.source_id}_s{self.k}")
        except InvalidNameError:
            raise ValueError(f"{self.source_id}: too long an id for a stretch's episode "
                             f"({self.source_id}_s{self.k})") from None

    def facts(self) -> dict[str, str]:
        """The custom_data an exported stretch carries: its source and range."""
        return {KEY_SOURCE_ID: self.source_id, KEY_SOURCE_RANGE: json.dumps(
            {"frames": [self.start, self.stop], "time_ns": [self.start_ns, self.end_ns],
             "stretch": self.k, "score": self.score}, sort_keys=True)}

    def locate(self, timestamps_ns: np.ndarray) -> tuple[int, int]:
        """``[a, b)``: this piece's frames in an episode read with ``timestamps_ns``."""
        ts = np.asarray(timestamps_ns, dtype=np.int64)
        if not self.timed:
            if len(ts) != self.frames:
                raise ValueError(f"{self.source_id}: the curation counts {self.frames} frames, "
                                 f"the episode read has {len(ts)}; read it as the curation did")
            return self.start, self.stop
        a = int(np.searchsorted(ts, self.start_ns))
        b = a + self.length
        if a >= len(ts) or ts[a] != self.start_ns or b > len(ts) or ts[b - 1] != self.end_ns:
            raise ValueError(f"{self.source_id}: frames [{self.start}, {self.stop}) of the "
                             f"curation ({self.start_ns}..{self.end_ns} ns) are not samples of "
                             "the episode read now; read it as the curation did")
        return a, b


def default_min_frames(checkpoint: Path | str | None = None) -> int:
    """The shortest stretch exported: the chunk H of ``checkpoint``'s policy, else the
    default policy's."""
    from athena_ros.policy.config import PolicyConfig

    if checkpoint is None:
        return PolicyConfig.__dataclass_fields__["horizon"].default
    from athena_ros.policy.checkpoint import read_policy_config

    return read_policy_config(Path(checkpoint)).horizon


def pieces_of(frames: DemoFrames, min_frames: int) -> tuple[list[Piece], list[str]]:
    """The kept stretches of one demo as pieces, and a note for each shorter than
    ``min_frames`` (dropped; also logged)."""
    weights = None if frames.weights is None else frames.frame_weights()
    out, notes = [], []
    for k, s in enumerate(frames.kept()):
        if s.length < min_frames:
            notes.append(f"{frames.episode_id}: kept stretch {k} (frames {s.start}..{s.stop}) "
                         f"has {s.length} frames, fewer than the policy's chunk of "
                         f"{min_frames}: dropped")
            log.warning("%s", notes[-1])
            continue
        out.append(Piece(frames.episode_id, k, s.start, s.stop, s.start_ns, s.end_ns,
                         frames.frames, s.score,
                         None if weights is None else weights[s.start:s.stop]))
    return out, notes


@dataclass
class Selection:
    """What a result selects: the demos used (result order), and for the demos it curates
    frame by frame, their pieces; ``notes`` says which stretches were dropped."""

    granularity: str
    demos: list[str]
    pieces: dict[str, list[Piece]] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    source_reading: dict[str, str] = field(default_factory=dict)

    @property
    def weighted(self) -> bool:
        return any(p.weights is not None for ps in self.pieces.values() for p in ps)

    def trimmed(self, episode_id: str) -> list[Piece] | None:
        """The pieces of a demo used in part (or weighted), None for one used whole."""
        ps = self.pieces.get(episode_id)
        if ps is None or (len(ps) == 1 and ps[0].whole and ps[0].weights is None):
            return None
        return ps

    def cut(self, episode_id: str) -> list[Piece] | None:
        """The pieces of a demo cut into stretches, None for one used whole (weighted or
        not): what export writes as new episodes."""
        ps = self.pieces.get(episode_id)
        return None if ps is None or (len(ps) == 1 and ps[0].whole) else ps


def selection(result: Mapping[str, Any], min_frames: int) -> Selection:
    """The :class:`Selection` of a result dict (module docstring)."""
    granularity = str(result.get("granularity") or "demo")
    if granularity not in GRANULARITIES:
        raise ValueError(f"unknown granularity {granularity!r}; expected one of "
                         f"{', '.join(GRANULARITIES)}")
    if min_frames < 1:
        raise ValueError(f"min_frames must be >= 1, got {min_frames}")
    frames = frame_map(result.get("frames"))
    pieces, notes = {}, []
    for eid, f in frames.items():
        pieces[eid], dropped = pieces_of(f, min_frames)
        notes += dropped
    demos = []
    for d in result.get("demos", []):
        eid = d["episode_id"]
        if pieces.get(eid) or (eid not in frames and d.get("kept")):
            demos.append(eid)
    return Selection(granularity, demos, {k: v for k, v in pieces.items() if v}, notes,
                     dict(result.get("source_reading") or {}))


def read_result(path: Path | str) -> dict[str, Any]:
    """A curation result JSON as a dict (ValueError naming the file when unreadable)."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf8"))
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: unreadable curation result ({exc})") from None
    if not isinstance(data, dict) or not isinstance(data.get("demos"), list):
        raise ValueError(f"{path}: not a curation result (no demos list)")
    return data


def kept_frames(sel: Selection, episodes: Sequence[Any]) -> dict[str, Any]:
    """Episode id -> :class:`~athena_ros.policy.data.KeptFrames` of the episodes the
    selection trains on in part or with weights, located in each episode as read."""
    from athena_ros.policy.data import KeptFrames

    out = {}
    for e in episodes:
        pieces = sel.trimmed(e.episode_id)
        if pieces is None:
            continue
        ranges = [p.locate(e.timestamps_ns) for p in pieces]
        weights = None
        if sel.weighted:
            weights = np.ones(e.length)
            for p, (a, b) in zip(pieces, ranges, strict=True):
                if p.weights is not None:
                    weights[a:b] = p.weights
        out[e.episode_id] = KeptFrames(e.length, tuple(ranges), weights)
    return out


def summary(sel: Selection, kept: Mapping[str, Any]) -> dict[str, Any]:
    """What a training on a selection says of it (the checkpoint's config and the CLI)."""
    return {"granularity": sel.granularity, "demos": len(sel.demos),
            "trimmed_demos": len(kept), "weighted": sel.weighted,
            "dropped_stretches": list(sel.notes)}
