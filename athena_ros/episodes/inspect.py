"""What a bag, an HDF5 episode, a dataset or a LeRobot dataset holds (``athena-ros inspect``).

For each stream (a bag's topic, an HDF5 dataset, a LeRobot column) its type, message count,
rate and duration; the episode facts; the gaps found when the streams are synchronized to the
sample clock (samples before a stream's first message or after its last, samples whose latest
message is older than the tolerance: what the reader would trim or count); which installed
mapping fits, and where none does a proposed mapping YAML built from the JointState and Image
topics found (:mod:`athena_ros.episodes.propose`). A dataset directory lists its episodes'
facts and inspects the first readable one. ``--json`` prints the same as one JSON object.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from athena_ros.episodes.errors import EpisodeError
from athena_ros.episodes.mapping import ATHENA, TopicMapping, load_mapping, mapping_names
from athena_ros.episodes.observation import COMPRESSED_IMAGE_TYPE, IMAGE_TYPE
from athena_ros.episodes.readers import aloha_hdf5 as hdf5
from athena_ros.episodes.topics import JOINT_STATE_TYPE

NS = 1_000_000_000


def stream_summary(name: str, kind: str, stamps_ns: Sequence[int] | np.ndarray,
                   shape: Sequence[int] | None = None) -> dict[str, Any]:
    """Count, duration, mean rate and largest gap of one stream's message times."""
    t = np.asarray(stamps_ns, dtype=np.int64)
    duration = float(t[-1] - t[0]) / NS if len(t) > 1 else 0.0
    out: dict[str, Any] = {
        "name": name, "type": kind, "count": int(len(t)), "duration_s": round(duration, 6),
        "rate_hz": round((len(t) - 1) / duration, 3) if duration > 0 else None,
        "max_gap_s": round(float(np.diff(t).max()) / NS, 6) if len(t) > 1 else None,
    }
    if shape is not None:
        out["shape"] = [int(s) for s in shape]
    return out


def sync_gaps(clock: np.ndarray, streams: Mapping[str, np.ndarray],
              tolerance_ms: float) -> list[dict[str, Any]]:
    """Per stream, what synchronizing it to ``clock`` by the latest message at or before each
    sample finds: samples before its first message, samples more than the tolerance after its
    last one, and samples whose message is older than the tolerance (and the oldest age)."""
    tol = int(tolerance_ms * 1e6)
    out = []
    for name, stamps in streams.items():
        s = np.sort(np.asarray(stamps, dtype=np.int64))
        if not len(s) or not len(clock):
            out.append({"stream": name, "before_first": int(len(clock)), "after_last": 0,
                        "late": 0, "max_age_ms": None})
            continue
        before = clock < s[0]
        after = clock > s[-1] + tol
        inside = ~before & ~after
        idx = np.clip(np.searchsorted(s, clock[inside], side="right") - 1, 0, None)
        age = clock[inside] - s[idx]
        out.append({
            "stream": name, "before_first": int(before.sum()), "after_last": int(after.sum()),
            "late": int((age > tol).sum()),
            "max_age_ms": round(float(age.max()) / 1e6, 3) if age.size else None,
        })
    return out


def mapping_fit(mapping: TopicMapping, joints: Mapping[str, Sequence[str]],
                cameras: Sequence[str]) -> dict[str, Any]:
    """Whether ``mapping`` reads an episode whose joint streams carry ``joints`` (stream ->
    joint names) and whose image streams are ``cameras``; what is missing when it does not."""
    missing = []
    for group in mapping.state + mapping.action:
        if group.topic not in joints:
            missing.append(f"stream {group.topic}")
            continue
        have = set(joints[group.topic])
        missing += [f"joint {j} of {group.topic}" for j in group.joints if j not in have]
    return {"mapping": mapping.name, "fits": not missing, "missing": sorted(set(missing)),
            "cameras": [c for c in mapping.cameras if c in set(cameras)]}


def installed_mappings() -> list[TopicMapping]:
    """Our own layout and every installed mapping that loads."""
    out = [ATHENA]
    for name in mapping_names():
        try:
            out.append(load_mapping(name))
        except ValueError:
            continue
    return out


def inspect_bag(path: Path, tolerance_ms: float) -> dict[str, Any]:
    """Streams, facts, sync gaps and mapping fits of one rosbag2 episode directory."""
    from rosbags.highlevel import AnyReader

    from athena_ros.episodes.labels import read_metadata
    from athena_ros.episodes.writer import TYPESTORE

    custom = dict(read_metadata(path).get("custom_data") or {})
    stamps: dict[str, list[int]] = {}
    types: dict[str, str] = {}
    joints: dict[str, list[str]] = {}
    try:
        with AnyReader([path], default_typestore=TYPESTORE) as reader:
            for conn in reader.connections:
                types[conn.topic] = conn.msgtype
            for conn, ts, raw in reader.messages():
                stamps.setdefault(conn.topic, []).append(ts)
                if conn.msgtype == JOINT_STATE_TYPE and conn.topic not in joints:
                    joints[conn.topic] = [str(n) for n in
                                          reader.deserialize(raw, conn.msgtype).name]
    except Exception as exc:  # rosbags raises many kinds on damaged files
        raise EpisodeError(f"{path}: unreadable bag ({type(exc).__name__}: {exc})") from exc
    cameras = [t for t, k in types.items() if k in (IMAGE_TYPE, COMPRESSED_IMAGE_TYPE)]
    streams = [stream_summary(t, types[t], stamps.get(t, [])) for t in sorted(types)]
    fits = [mapping_fit(m, joints, cameras) for m in installed_mappings()]
    fitting = next((m for m, f in zip(installed_mappings(), fits, strict=True) if f["fits"]),
                   None)
    clock_topic = fitting.action[0].topic if fitting else _guess_clock(joints, stamps)
    clock = np.asarray(stamps.get(clock_topic, []), dtype=np.int64) if clock_topic else None
    gaps = [] if clock is None else sync_gaps(
        clock, {t: np.asarray(v) for t, v in stamps.items() if t != clock_topic}, tolerance_ms)
    report = {"path": str(path), "format": "rosbag2", "facts": custom, "streams": streams,
              "clock": clock_topic, "sync_gaps": gaps, "mappings": fits}
    if not any(f["fits"] for f in fits):
        from athena_ros.episodes.propose import propose_mapping

        report["proposed_mapping"] = propose_mapping(joints, cameras, types)
    return report


def _guess_clock(joints: Mapping[str, Sequence[str]],
                 stamps: Mapping[str, Sequence[int]]) -> str | None:
    """Without a fitting mapping: ``/action`` if recorded, else the busiest JointState topic."""
    if "/action" in stamps:
        return "/action"
    return max(joints, key=lambda t: len(stamps.get(t, ())), default=None)


def inspect_hdf5(path: Path, tolerance_ms: float) -> dict[str, Any]:
    """Datasets (shape, dtype), facts and sync of an ALOHA/ACT HDF5 episode (one 50 Hz clock:
    every dataset has one row per sample, so there are no gaps unless lengths differ)."""
    import h5py

    rows: list[tuple[str, str, tuple[int, ...]]] = []
    try:
        with h5py.File(path, "r") as f:
            f.visititems(lambda name, obj: rows.append((f"/{name}", str(obj.dtype), obj.shape))
                         if isinstance(obj, h5py.Dataset) else None)
    except OSError as exc:
        raise EpisodeError(f"{path}: unreadable HDF5 file ({exc})") from None
    length = next((shape[0] for name, _, shape in rows if name == hdf5.ACTION), 0)
    clock = np.arange(length, dtype=np.int64) * hdf5.DT_NS
    streams = [stream_summary(n, d, np.arange(s[0] if s else 0) * hdf5.DT_NS, s)
               for n, d, s in rows]
    gaps = sync_gaps(clock, {n: np.arange(s[0] if s else 0) * hdf5.DT_NS for n, _, s in rows
                             if n != hdf5.ACTION}, tolerance_ms)
    return {"path": str(path), "format": "hdf5", "facts": hdf5.read_sidecar(path),
            "streams": streams, "clock": hdf5.ACTION, "sync_gaps": gaps,
            "mappings": [{"mapping": "hdf5", "fits": True, "missing": [],
                          "cameras": [n.rsplit("/", 1)[1] for n, _, _ in rows
                                      if n.startswith(hdf5.IMAGES + "/")]}]}


def inspect_dataset(path: Path, tolerance_ms: float) -> dict[str, Any]:
    """The catalog of a dataset directory and the inspection of its first readable episode."""
    from athena_ros.episodes.reader import list_episodes

    infos = list_episodes(path)
    episodes = [{"episode_id": i.episode_id, "kind": i.kind, "task": i.task, "label": i.label,
                 "length": i.length, "error": i.error, "flagged": i.flagged} for i in infos]
    first = next((i for i in infos if i.ok), None)
    return {"path": str(path), "format": "dataset", "episodes": episodes,
            "first_episode": inspect_path(first.path, tolerance_ms) if first else None}


def lerobot_joints(meta: Any) -> dict[str, list[str]]:
    """Vector column -> its entries' names, of a LeRobot dataset's metadata: what a mapping's
    "topics" and joints are matched against (:func:`mapping_fit`)."""
    return {k: meta.names(k) for k, f in meta.features.items()
            if f.get("dtype") in ("float32", "float64") and len(f.get("shape") or ()) == 1
            and (f.get("shape") or [0])[0] > 1}


def inspect_lerobot(root: Path, tolerance_ms: float) -> dict[str, Any]:
    """Columns (dtype, shape, rows, rate), episodes with their facts, the first episode's
    synchronization (its rows' timestamps and each camera's frames against the sample clock)
    and the mapping fits of a LeRobot dataset root."""
    from athena_ros.episodes.reader import list_episodes
    from athena_ros.episodes.readers.lerobot import meta as M
    from athena_ros.episodes.readers.lerobot import read as L

    meta = M.load_meta(root)
    frames = sum(e.length for e in meta.episodes.values())
    streams = [{"name": k, "type": str(f.get("dtype")), "shape": f.get("shape"),
                "count": frames, "rate_hz": meta.fps, "duration_s": round(frames / meta.fps, 6),
                "max_gap_s": None} for k, f in meta.features.items()]
    report: dict[str, Any] = {
        "path": str(root), "format": "lerobot", "streams": streams,
        "facts": {"codebase_version": meta.version, "fps": meta.fps,
                  "episodes": len(meta.episodes), "frames": frames,
                  "tasks": sorted({t for e in meta.episodes.values() for t in e.tasks}),
                  "sidecar": str(M.sidecar_path(root))},
        "episodes": [{"episode_id": i.episode_id, "kind": i.kind, "task": i.task,
                      "label": i.label, "length": i.length, "error": i.error}
                     for i in list_episodes(root)]}
    joints = lerobot_joints(meta)
    report["mappings"] = [mapping_fit(m, joints, meta.cameras) for m in installed_mappings()]
    if meta.episodes:
        ep = meta.episodes[min(meta.episodes)]
        report["clock"] = f"timestamp of {ep.name}"
        try:
            table = L._table(meta, ep, [])
            clock = L.stamps_ns(table.column("timestamp").to_numpy(), meta.fps)
            cams = {}
            for key, video in ep.videos.items():
                cams[key], _ = L.decode_video(video, meta.fps, (4, 4), str(root / ep.name))
        except EpisodeError as exc:  # the catalog above names it too
            report["sync_error"] = str(exc)
        else:
            grid = np.round(np.arange(ep.length) * (NS / meta.fps)).astype(np.int64)
            report["sync_gaps"] = sync_gaps(clock, {"fps grid": grid, **cams}, tolerance_ms)
    if not any(f["fits"] for f in report["mappings"]):
        from athena_ros.episodes.propose import propose_mapping

        report["proposed_mapping"] = propose_mapping(
            {k: v for k, v in joints.items() if k in ("observation.state", "action")},
            meta.cameras, {})
    return report


def inspect_path(path: Path | str, tolerance_ms: float = 30.0) -> dict[str, Any]:
    """The inspection report of ``path`` (see the module docstring); EpisodeError if unknown."""
    path = Path(path)
    if (path / "meta" / "info.json").is_file():
        return inspect_lerobot(path, tolerance_ms)
    if hdf5.is_hdf5_episode(path):
        return inspect_hdf5(path, tolerance_ms)
    if (path / "metadata.yaml").is_file():
        return inspect_bag(path, tolerance_ms)
    if path.is_dir():
        return inspect_dataset(path, tolerance_ms)
    raise EpisodeError(f"{path}: not a bag directory, an .hdf5 episode, a dataset directory "
                       "or a LeRobot dataset (meta/info.json)")


def format_report(report: Mapping[str, Any], indent: str = "") -> str:
    """The report as text for a terminal."""
    lines = [f"{indent}{report['path']} ({report['format']})"]
    if report["format"] in ("dataset", "lerobot") and "episodes" in report:
        lines.append(f"{indent}episodes: {len(report['episodes'])}")
        for e in report["episodes"]:
            facts = ", ".join(f"{k}={e[k]}" for k in ("kind", "task", "label", "length")
                              if e.get(k) is not None)
            lines.append(f"{indent}  {e['episode_id']}: {e.get('error') or facts}")
    if report.get("facts"):
        lines.append(f"{indent}facts: " + ", ".join(f"{k}={v}" for k, v in
                                                    sorted(report["facts"].items())))
    if report.get("streams"):
        lines.append(f"{indent}{'stream':44} {'type':28} {'count':>6} {'rate Hz':>8} "
                     f"{'dur s':>8}")
        for s in report["streams"]:
            rate = "-" if s["rate_hz"] is None else f"{s['rate_hz']:.2f}"
            lines.append(f"{indent}{s['name']:44} {s['type']:28} {s['count']:>6} {rate:>8} "
                         f"{s['duration_s']:>8.3f}")
    if report.get("clock"):
        tol = report.get("tolerance_ms", 30)
        lines.append(f"{indent}sync to {report['clock']} (tolerance {tol} ms):")
        for g in report.get("sync_gaps", []):
            lines.append(f"{indent}  {g['stream']}: {g['before_first']} samples before its "
                         f"first message, {g['after_last']} after its last, {g['late']} late "
                         f"(oldest {g['max_age_ms']} ms)")
    if report.get("sync_error"):
        lines.append(f"{indent}sync not checked: {report['sync_error']}")
    for f in report.get("mappings", []):
        state = "fits" if f["fits"] else "does not fit: missing " + ", ".join(f["missing"][:4])
        more = f" (+{len(f['missing']) - 4} more)" if len(f["missing"]) > 4 else ""
        lines.append(f"{indent}mapping {f['mapping']}: {state}{'' if f['fits'] else more}")
    if report.get("proposed_mapping"):
        lines.append(f"{indent}no installed mapping fits; proposed mapping (edit, save as "
                     "NAME.yaml, pass --mapping NAME.yaml):")
        lines += [indent + "  " + line for line in report["proposed_mapping"].splitlines()]
    if report.get("first_episode"):
        lines.append(f"{indent}first readable episode:")
        lines.append(format_report(report["first_episode"], indent + "  "))
    return "\n".join(lines)
