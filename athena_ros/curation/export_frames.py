"""Exporting a curation inside demonstrations (``segment`` / ``weights`` results): each kept
stretch a new episode, and the frame weights in a plain file (:mod:`athena_ros.curation.export`
calls this; which stretches, their ids and ranges: :mod:`athena_ros.curation.trim`).

* A stretch of a bag is a **time-ranged copy** of it (:func:`copy_bag_pieces`): the clock
  topic's messages (the mapping's first action topic) with log time in the stretch's
  ``[first, last]`` sample time, every other topic's messages in that range plus, on each side,
  its nearest message outside it. The reader pairs each sample with the nearest message of
  each stream (a camera: the newest at or before it), and those neighbours are what the
  stretch's edge samples were paired with in the source, so the copy reads back as exactly
  the source's samples ``[start, stop)``: the same actions, joint states and frames. Messages
  are copied as recorded (CDR bytes, QoS, definitions); ``custom_data`` is the source's, with
  the new id and length and the source and range (``athena.source_episode_id``,
  ``athena.source_range``).
* Episodes of other formats (LeRobot, HDF5) are read and the stretch written as a bag of our
  topics (:func:`write_piece_bags`), as the export writes them whole.
* Weights go to ``sample_weights.csv`` and ``sample_weights.parquet`` (:func:`write_weights`),
  one row per exported frame: ``episode`` (the exported episode: its id, or its
  ``episode_index`` in a LeRobot export), ``frame`` (the frame in it, from 0), ``weight``.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from athena_ros.curation.trim import Piece
from athena_ros.episodes import facts as F

WEIGHTS_STEM = "sample_weights"


class _PieceWriter:
    """One time-ranged copy being written: offered every message of the source in time
    order, it keeps those of its range and each other topic's neighbours outside it."""

    def __init__(self, path: Path, span: tuple[int, int], clock_topic: str) -> None:
        from athena_ros.episodes.mcap_bag import BagFile
        from athena_ros.episodes.writer import TYPESTORE

        self.bag = BagFile(path, TYPESTORE)
        self.bag.open()
        self.start, self.end = span
        self.clock = clock_topic
        self.pending: dict[int, tuple[Any, int, bytes]] = {}  # conn id -> last before start
        self.started = False
        self.after: set[int] = set()  # conns whose first message past the end is written
        self.index: dict[int, int] = {}
        self.samples = 0

    def offer(self, conn: Any, ts: int, raw: bytes) -> None:
        other = conn.topic != self.clock
        if ts < self.start:
            if other:
                self.pending[conn.id] = (conn, ts, raw)
            return
        if not self.started:  # messages come in time order: no earlier one follows
            self.started = True
            for c, t, r in sorted(self.pending.values(), key=lambda m: m[1]):
                self._write(c, t, r)
        if ts <= self.end:
            self._write(conn, ts, raw)
            self.samples += not other
        elif other and conn.id not in self.after:
            self.after.add(conn.id)
            self._write(conn, ts, raw)

    def _write(self, conn: Any, ts: int, raw: bytes) -> None:
        from athena_ros.episodes.topics import reliable_qos
        from athena_ros.episodes.writer import TYPESTORE

        if conn.id not in self.index:
            qos = getattr(conn.ext, "offered_qos_profiles", None) or [reliable_qos()]
            known = conn.msgtype in TYPESTORE.fielddefs  # else the bag's own definition
            self.index[conn.id] = self.bag.add_topic(
                conn.topic, conn.msgtype, qos, None if known else conn.msgdef.data,
                None if known else conn.digest)
        self.bag.write(self.index[conn.id], ts, raw)


def copy_bag_pieces(src: Path, out: Path, pieces: Sequence[Piece], sample_ns: np.ndarray,
                    clock_topic: str) -> list[Path]:
    """Write each piece of the bag ``src`` as the time-ranged copy ``out/<piece id>``
    (module docstring); ``sample_ns``: the source's sample times as read now. Raises
    ValueError when a copy would not hold the piece's samples."""
    from rosbags.highlevel import AnyReader

    from athena_ros.episodes.labels import read_metadata
    from athena_ros.episodes.writer import TYPESTORE

    source_facts = dict(read_metadata(src).get("custom_data") or {})
    spans = []
    for p in pieces:
        a, b = p.locate(sample_ns)
        spans.append((int(sample_ns[a]), int(sample_ns[b - 1])))
    writers = [_PieceWriter(out / p.episode_id, span, clock_topic)
               for p, span in zip(pieces, spans, strict=True)]
    try:
        with AnyReader([src], default_typestore=TYPESTORE) as reader:
            for conn, ts, raw in reader.messages():
                for w in writers:
                    w.offer(conn, ts, raw)
        for p, w, (first, last) in zip(pieces, writers, spans, strict=True):
            if w.samples != p.length:
                raise ValueError(f"{src}: {clock_topic} has {w.samples} messages in "
                                 f"{first}..{last} ns, stretch {p.k} has {p.length} samples")
            facts = {**source_facts, F.KEY_EPISODE_ID: p.episode_id,
                     F.KEY_LENGTH: str(p.length), **p.facts()}
            for key, value in (("athena.start_ns", first), ("athena.stop_ns", last)):
                if key in facts:  # the recorder's span: now the stretch's
                    facts[key] = str(value)
            w.bag.finish(facts)
    except BaseException:
        for w in writers:
            w.bag.abort()
        raise
    return [out / p.episode_id for p in pieces]


def slice_episode(e: Any, p: Piece) -> Any:
    """The episode ``e`` cut to piece ``p`` (located by time), under the piece's id, with
    the source and range in its ``custom_data``."""
    a, b = p.locate(e.timestamps_ns)
    cut = slice(a, b)
    return dataclasses.replace(
        e, episode_id=p.episode_id, timestamps_ns=e.timestamps_ns[cut], qpos=e.qpos[cut],
        qvel=e.qvel[cut], actions=e.actions[cut],
        object_pose=None if e.object_pose is None else e.object_pose[cut],
        images={c: v[cut] for c, v in e.images.items()},
        custom_data={**e.custom_data, F.KEY_EPISODE_ID: p.episode_id,
                     F.KEY_LENGTH: str(b - a), **p.facts()})


def write_piece_bags(e: Any, pieces: Sequence[Piece], out: Path) -> list[Path]:
    """Each piece of an episode read from another format as a bag of our topics in ``out``."""
    from athena_ros.episodes import write_episode

    paths = []
    for p in pieces:
        s = slice_episode(e, p)
        extra = {k: v for k, v in s.custom_data.items()
                 if k in (F.KEY_SOURCE_EPISODE_ID, F.KEY_SOURCE_RANGE, F.KEY_SIM_GROUND_TRUTH)}
        bag = write_episode(out, "bags", s.episode_id, kind=s.kind, task=s.task, qpos=s.qpos,
                            qvel=s.qvel, actions=s.actions, object_pose=s.object_pose,
                            timestamps_ns=s.timestamps_ns, images=s.images or None,
                            success=s.success, facts=extra)
        os.replace(bag, out / bag.name)
        paths.append(out / bag.name)
    return paths


def weights_of(pieces: Sequence[Piece] | None, length: int) -> np.ndarray:
    """(length,) weights of an exported episode: its piece's, else 1."""
    if pieces and len(pieces) == 1 and pieces[0].weights is not None:
        return np.asarray(pieces[0].weights, dtype=np.float64)
    return np.ones(length)


def write_weights(out: Path, rows: Sequence[tuple[Any, np.ndarray]]) -> list[str]:
    """``sample_weights.csv`` and ``.parquet`` in ``out`` from (episode, weights) rows; the
    names written."""
    import pyarrow as pa
    import pyarrow.csv as pcsv
    import pyarrow.parquet as pq

    episodes = [ep for ep, w in rows for _ in range(len(w))]
    table = pa.table({
        "episode": pa.array(episodes),
        "frame": pa.array(np.concatenate([np.arange(len(w)) for _, w in rows]), pa.int64()),
        "weight": pa.array(np.concatenate([np.asarray(w, np.float64) for _, w in rows])),
    })
    pq.write_table(table, out / f"{WEIGHTS_STEM}.parquet")
    pcsv.write_csv(table, out / f"{WEIGHTS_STEM}.csv")
    return [f"{WEIGHTS_STEM}.csv", f"{WEIGHTS_STEM}.parquet"]


def range_rows(sel: Any, infos: Sequence[Any]) -> list[dict[str, Any]]:
    """``--format list``'s ranges: per exported episode its id, source, frames [start, stop)
    of the source as curated and the bag times of its first and last sample (None: whole)."""
    out = []
    for info in infos:
        pieces = sel.pieces.get(info.episode_id) if sel is not None else None
        if not pieces:
            out.append({"episode_id": info.episode_id, "source_episode_id": info.episode_id,
                        "frames": None, "time_ns": None})
            continue
        out += [{"episode_id": p.episode_id, "source_episode_id": p.source_id,
                 "frames": [p.start, p.stop],
                 "time_ns": [p.start_ns, p.end_ns] if p.timed else None} for p in pieces]
    return out
