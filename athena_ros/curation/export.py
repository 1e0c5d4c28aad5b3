"""A curation's kept episodes in the form a user's trainer reads (``athena-ros export
RESULT.json --to DIR --format rosbag2|lerobot|list``). The source dataset is never modified,
moved or deleted.

* ``rosbag2``: a dataset directory of the kept bags, each file hard-linked (copied where the
  destination is on another file system); HDF5 episodes with their sidecars likewise. Tools
  that rewrite a bag's files in place would write through a hard link: ours (``athena-ros
  tag``, the labeler) replace files atomically, which leaves the source's inode alone.
  Episodes of a LeRobot dataset are written as bags of our topics (cameras as
  ``/<camera>/camera/color/image_rect_raw`` at their recorded size).
* ``lerobot``: a LeRobot **v3.0** dataset of the kept episodes, re-indexed 0..n-1
  (:mod:`athena_ros.episodes.readers.lerobot.write`), cameras as H.264 mp4 at their recorded size;
  the source ids, kinds and labels in the sidecar ``DIR.athena.json`` beside it.
* ``list``: ``DIR/episodes.txt`` (one kept id a line) and ``DIR/episodes.json`` with the ids
  and, for a LeRobot source, their ``episode_index`` values (LeRobot's ``--dataset.episodes``).

A ``segment`` or ``weights`` result (a curation inside demonstrations,
:mod:`athena_ros.curation.trim`) exports each kept stretch of a demo as a new episode
``<id>_s<k>`` with its frames re-indexed from 0: for ``rosbag2`` a time-ranged copy of the bag,
its source and range in ``custom_data`` (:mod:`athena_ros.curation.export_frames`); for
``lerobot`` an episode of its own (one per stretch, so a cut never joins two frames that were
apart); ``list`` adds each episode's range (``episodes.json`` ``ranges``, ``ranges.csv``). A
demo kept whole exports as before. A stretch shorter than ``min_frames`` (the policy's chunk H:
``--checkpoint``'s, else :class:`~athena_ros.policy.config.PolicyConfig`'s default) is dropped,
logged and listed in the summary's ``dropped``. Frame weights go in a ``sample_weight`` column
(``lerobot``) and, for every format, in ``sample_weights.csv`` / ``.parquet`` (episode, frame,
weight) in ``DIR``.

``--rollouts`` adds the labeled rollouts the curation used, so the export can be curated
again. Everything is written into a hidden temporary directory beside ``DIR`` and renamed into
place at the end: an export is complete or absent. ``DIR`` must not exist (or be empty) and
must not lie inside the source.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from athena_ros.curation import trim
from athena_ros.episodes.errors import EpisodeError

FORMATS = ("rosbag2", "lerobot", "list")


class ExportError(ValueError):
    """An export that cannot be made, with the reason."""


def _selection(result: dict[str, Any], rollouts: bool, sel: Any) -> list[str]:
    ids = list(sel.demos)  # kept demos; with frames, those with a kept stretch (trim)
    if rollouts:
        ids += [r["episode_id"] for r in result.get("rollouts", [])]
    if not ids:
        raise ExportError("the result keeps no episodes")
    return ids


def _catalog(source: Path, ids: Sequence[str]) -> list[Any]:
    from athena_ros.episodes.reader import list_episodes

    try:
        catalog = {i.episode_id: i for i in list_episodes(source)}
    except EpisodeError as exc:
        raise ExportError(str(exc)) from None
    if missing := [i for i in ids if i not in catalog or not catalog[i].ok]:
        raise ExportError(f"{source}: kept episode(s) {', '.join(missing[:5])} are missing or "
                          "unreadable now; curate again")
    return [catalog[i] for i in ids]


def _link_tree(src: Path, dst: Path) -> tuple[int, int]:
    """Hard-link (else copy) every file of ``src`` (a file or a directory) to ``dst``."""
    linked = copied = 0
    files = [src] if src.is_file() else sorted(p for p in src.rglob("*") if p.is_file())
    for f in files:
        target = dst if src.is_file() else dst / f.relative_to(src)
        target.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.link(f, target)
            linked += 1
        except OSError:  # another file system, or links not allowed: copy
            shutil.copy2(f, target)
            copied += 1
    return linked, copied


def _cut(info: Any, out: Path, mapping: Any, cameras: Sequence[str] | None,
         pieces: Sequence[Any]) -> None:
    """The kept stretches of one episode as new episodes in ``out``: time-ranged copies of a
    bag, bags of our topics for other formats."""
    from athena_ros.curation import export_frames as EF
    from athena_ros.episodes.reader import read_episode

    path = Path(info.path)
    try:
        if (path / "metadata.yaml").is_file():
            samples = read_episode(path, mapping, None, None).timestamps_ns
            EF.copy_bag_pieces(path, out, pieces, samples, mapping.action[0].topic)
        else:
            EF.write_piece_bags(read_native(info, mapping, cameras), pieces, out)
    except (EpisodeError, ValueError) as exc:
        raise ExportError(str(exc)) from None


def export_rosbag2(infos: Sequence[Any], out: Path, mapping: Any,
                   cameras: Sequence[str] | None, sel: Any = None) -> dict[str, Any]:
    """Bags and HDF5 files hard-linked; LeRobot episodes written as bags (our topics); the
    kept stretches of ``sel`` (a curation inside demos) as new episodes, weights beside."""
    from athena_ros.curation import export_frames as EF
    from athena_ros.episodes import write_episode
    from athena_ros.episodes.readers.lerobot import read as lerobot

    linked = copied = written = cut = 0
    weights = []
    for info in infos:
        path = Path(info.path)
        pieces = sel.cut(info.episode_id) if sel is not None else None
        if pieces:
            _cut(info, out, mapping, cameras, pieces)
            cut += len(pieces)
            weights += [(p.episode_id, EF.weights_of([p], p.length)) for p in pieces]
            continue
        if sel is not None and sel.weighted:
            length = info.length or read_native(info, mapping, ()).length
            weights.append((info.episode_id, EF.weights_of(sel.pieces.get(info.episode_id),
                                                           length)))
        if lerobot.LeRobotReader().recognizes(path):
            e = read_native(info, mapping, cameras)
            bag = write_episode(out, "bags", e.episode_id, kind=e.kind, task=e.task,
                                qpos=e.qpos, qvel=e.qvel, actions=e.actions,
                                timestamps_ns=e.timestamps_ns, images=e.images or None,
                                success=e.success)
            os.replace(bag, out / bag.name)
            written += 1
            continue
        parts = [path] + ([path.with_suffix(".json")] if path.suffix == ".hdf5"
                          and path.with_suffix(".json").is_file() else [])
        for p in parts:
            n_link, n_copy = _link_tree(p, out / p.name)
            linked, copied = linked + n_link, copied + n_copy
    if (out / "bags").is_dir():
        (out / "bags").rmdir()
    summary = {"episodes": len(infos) + cut - sum(1 for i in infos if sel is not None
                                                  and sel.cut(i.episode_id)),
               "files_linked": linked, "files_copied": copied, "bags_written": written}
    if sel is not None and sel.pieces:
        summary["stretches_cut"] = cut
    if weights:
        summary["weights"] = EF.write_weights(out, weights)
    return summary


def export_list(infos: Sequence[Any], out: Path, sel: Any = None) -> dict[str, Any]:
    from athena_ros.curation import export_frames as EF
    from athena_ros.episodes.readers.lerobot import meta as lerobot_meta

    ids = [i.episode_id for i in infos]
    indices = [int(m.group(1)) for i in infos
               if (m := lerobot_meta.EPISODE_RE.fullmatch(Path(i.path).name))
               and lerobot_meta.is_root(Path(i.path).parent)]
    out.mkdir(parents=True, exist_ok=True)
    (out / "episodes.txt").write_text("".join(f"{i}\n" for i in ids), encoding="utf8")
    data = {"episode_ids": ids, "episode_indices": indices if len(indices) == len(ids) else None}
    summary: dict[str, Any] = {"episodes": len(ids)}
    if sel is not None and sel.pieces:  # each exported episode's range of its source
        data["ranges"] = EF.range_rows(sel, infos)
        lines = ["episode_id,source_episode_id,start,stop,start_ns,end_ns"] + [
            ",".join(str(v) for v in (r["episode_id"], r["source_episode_id"],
                                      *(r["frames"] or ("", "")), *(r["time_ns"] or ("", ""))))
            for r in data["ranges"]]
        (out / "ranges.csv").write_text("\n".join(lines) + "\n", encoding="utf8")
        summary["ranges"] = len(data["ranges"])
    if sel is not None and sel.weighted:
        summary["weights"] = EF.write_weights(out, [
            (p.episode_id, EF.weights_of([p], p.length))
            for i in infos for p in sel.pieces.get(i.episode_id, [])])
    (out / "episodes.json").write_text(json.dumps(data, indent=1) + "\n", encoding="utf8")
    return summary


def export_lerobot(infos: Sequence[Any], out: Path, final: Path, mapping: Any,
                   cameras: Sequence[str] | None, sel: Any = None) -> dict[str, Any]:
    """Read the kept episodes (with their cameras at the recorded size) and write them; a
    demo cut into stretches (``sel``) as one episode per kept stretch, with its weights."""
    from athena_ros.atomic import write_atomic
    from athena_ros.curation import export_frames as EF
    from athena_ros.episodes.readers.lerobot.meta import sidecar_path
    from athena_ros.episodes.readers.lerobot.write import write_lerobot

    episodes, frames, weights = [], {}, []
    for info in infos:
        e = read_native(info, mapping, cameras)
        pieces = sel.cut(info.episode_id) if sel is not None else None
        try:
            parts = [(EF.slice_episode(e, p), [p]) for p in pieces] if pieces else [
                (e, sel.pieces.get(e.episode_id) if sel is not None else None)]
        except ValueError as exc:
            raise ExportError(str(exc)) from None
        for part, of in parts:
            episodes.append(part)
            weights.append(EF.weights_of(of, part.length))
            for c, v in part.images.items():
                frames.setdefault(c, []).append(v)
    frames = {c: v for c, v in frames.items() if len(v) == len(episodes)}
    weighted = sel is not None and sel.weighted
    sidecar = write_lerobot(out, episodes, frames, weights if weighted else None)
    write_atomic(sidecar_path(final), json.dumps(sidecar, indent=1, sort_keys=True) + "\n")
    summary = {"episodes": len(episodes), "cameras": sorted(frames), "layout": "LeRobot v3.0"}
    if weighted:
        summary["weights"] = EF.write_weights(out, list(enumerate(weights)))
    return summary


def read_native(info: Any, mapping: Any, cameras: Sequence[str] | None) -> Any:
    """The episode of catalog row ``info`` with its cameras (``cameras``, default the
    mapping's that it has), each at its own recorded size: one read per distinct size (a spec
    has one image size; reading a small wrist camera at a large one's size would stretch it)."""
    from athena_ros.episodes.observation import ObservationSpec, camera_name
    from athena_ros.episodes.reader import read_episode

    cams = tuple(cameras) if cameras is not None else tuple(camera_name(t) for t in
                                                            mapping.cameras)
    sizes = {c: s for c in cams if (s := native_size(Path(info.path), c, mapping))}
    groups: dict[tuple[int, int], tuple[str, ...]] = {}
    for cam, size in sizes.items():
        groups[size] = (*groups.get(size, ()), cam)
    try:
        if not groups:
            return read_episode(info.path, mapping, None, None)
        episode, images = None, {}
        for size, group in groups.items():
            spec = ObservationSpec(object_pose=False, cameras=group, image_size=size)
            episode = read_episode(info.path, mapping, None, spec)
            images.update(episode.images)
        return dataclasses.replace(episode, images={c: images[c] for c in sizes})
    except EpisodeError as exc:
        raise ExportError(str(exc)) from None


def native_size(path: Path, camera: str, mapping: Any) -> tuple[int, int] | None:
    """(H, W) of the camera's frames in the episode at ``path``, or None without them."""
    from athena_ros.episodes.observation import camera_name
    from athena_ros.episodes.readers.lerobot import meta as M
    from athena_ros.episodes.readers.lerobot import read as lerobot

    if lerobot.LeRobotReader().recognizes(path):
        meta = M.load_meta(path.parent)
        key = next((k for k in meta.cameras if camera_name(k) == camera), None)
        return tuple(meta.features[key]["shape"][:2]) if key else None
    topic = next((t for t in mapping.cameras if camera_name(t) == camera), None)
    if topic is None or not (path / "metadata.yaml").is_file():
        return None
    from rosbags.highlevel import AnyReader

    from athena_ros.episodes.observation import IMAGE_TYPE
    from athena_ros.episodes.writer import TYPESTORE

    with AnyReader([path], default_typestore=TYPESTORE) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        if not conns:  # (an empty list would read every topic)
            return None
        for conn, _, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.msgtype == IMAGE_TYPE:
                return int(msg.height), int(msg.width)
            from athena_ros.episodes.observation import compressed_pixels

            return compressed_pixels(str(msg.format), msg.data, topic).shape[:2]
    return None


#: Marks a directory this module wrote: only such a directory is replaced by a new export.
MARKER = ".athena_export.json"


def _target(to: Path, source: Path, replace: bool) -> None:
    if to.resolve().is_relative_to(source.resolve()):
        raise ExportError(f"{to} lies inside the source dataset {source}")
    if to.exists() and (not to.is_dir() or any(to.iterdir())):
        if not (replace and (to / MARKER).is_file()):
            raise ExportError(f"{to} exists and is not an empty directory"
                              + (" written by an export" if replace else ""))


def export(result_path: Path, to: Path, fmt: str, bags: Path | None = None,
           mapping: str | Path | None = None, rollouts: bool = False,
           cameras: Sequence[str] | None = None, min_frames: int | None = None
           ) -> dict[str, Any]:
    """Export the kept episodes (with ``rollouts`` also the rollouts used) of the result at
    ``result_path`` to ``to``; ``min_frames``: the shortest stretch exported (None:
    :func:`default_min_frames`)."""
    try:
        result = json.loads(Path(result_path).read_text(encoding="utf8"))
    except (OSError, ValueError) as exc:
        raise ExportError(f"{result_path}: unreadable result ({exc})") from None
    return export_result(result, to, fmt, bags, mapping, rollouts, cameras,
                         min_frames=min_frames)


def export_outcome(outcome: Any, fmt: str, to: Path,
                   checkpoint: Path | str | None = None) -> Path:
    """The curator's export of a fresh outcome: its kept demos, read with the mapping that
    scored them, replacing a previous export at ``to``; no stretch shorter than the chunk
    of ``checkpoint``'s policy (the one that scored them)."""
    from athena_ros.policy.checkpoint import CheckpointError

    try:
        min_frames = trim.default_min_frames(checkpoint)
    except (CheckpointError, OSError, ValueError, KeyError):  # a plug-in's: not our config
        min_frames = trim.default_min_frames()
    summary = export_result(outcome.to_dict(), Path(to), fmt, None, None, replace=True,
                            min_frames=min_frames)
    return Path(summary["to"])


def reading_mapping(result: dict[str, Any], mapping: str | Path | None) -> Any:
    """The mapping to read the result's episodes with: the one that read them for curation
    (its ``source_reading``), refused when ``mapping`` asks for another
    (:func:`athena_ros.episodes.source.mapping_for_reading`)."""
    from athena_ros.episodes.source import SourceReading, mapping_for_reading

    reading = SourceReading.from_dict(result.get("source_reading"))
    try:
        return mapping_for_reading(reading, mapping, f"result of {result.get('source')}")
    except EpisodeError as exc:
        raise ExportError(str(exc)) from None


def export_result(result: dict[str, Any], to: Path, fmt: str, bags: Path | None = None,
                  mapping: str | Path | None = None, rollouts: bool = False,
                  cameras: Sequence[str] | None = None, replace: bool = False,
                  min_frames: int | None = None) -> dict[str, Any]:
    """:func:`export` of a result already read; ``mapping`` (a spec, as ``--mapping``)
    must agree with the one the result was read with; ``replace`` swaps out a previous
    export."""
    if fmt not in FORMATS:
        raise ExportError(f"unknown format {fmt!r}; choose one of {', '.join(FORMATS)}")
    source = Path(bags or result.get("source") or "")
    if not str(source) or not source.is_dir():
        raise ExportError(f"no dataset directory (the result names {result.get('source')!r});"
                          " pass --bags DIR")
    topic_mapping = reading_mapping(result, mapping)
    to = Path(to)
    _target(to, source, replace)
    min_frames = trim.default_min_frames() if min_frames is None else min_frames
    try:
        sel = trim.selection(result, min_frames)
    except ValueError as exc:
        raise ExportError(str(exc)) from None
    infos = _catalog(source, _selection(result, rollouts, sel))
    if not result.get("frames"):
        sel = None  # a demo result: exported exactly as before
    to.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{to.name}.", dir=to.parent))
    old = to.parent / f"{tmp.name}.old"
    try:
        if fmt == "rosbag2":
            summary = export_rosbag2(infos, tmp, topic_mapping, cameras, sel)
        elif fmt == "list":
            summary = export_list(infos, tmp, sel)
        else:
            summary = export_lerobot(infos, tmp, to, topic_mapping, cameras, sel)
        summary = {"to": str(to), "format": fmt, "source": str(source), **summary}
        if sel is not None:
            summary |= {"granularity": sel.granularity, "min_frames": min_frames,
                        "dropped": sel.notes}
        (tmp / MARKER).write_text(json.dumps(summary) + "\n", encoding="utf8")
        if to.exists():
            os.replace(to, old)  # an empty directory, or a previous export (replace)
        os.replace(tmp, to)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        if old.exists() and not to.exists():
            os.replace(old, to)
        raise
    shutil.rmtree(old, ignore_errors=True)
    return summary
