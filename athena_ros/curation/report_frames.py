"""The report's view inside the demos (issue 37): each demo's influence over time.

For a ``segment`` or ``weights`` curation (:mod:`athena_ros.curation.stretches`) the HTML
report (:mod:`.report_html`) gets a section "Inside the demos". It shows the
:data:`TOP_DEMOS` demos that lost the most (frames removed, or weight taken away:
``sum(1 - w)``), each with:

* its per-frame influence over time, an inline SVG: the segmenter's frame utility
  (:func:`athena_ros.curation.segment.frame_utility`, unsmoothed, with the rule of the
  curation's method, scaled over every demo of the result as the segmenter scales it), the
  removed stretches shaded, and for ``weights`` the frame weights on a [0, 1] axis;
* the camera frame nearest in bag time to each removed stretch's first and last frame (of the
  demo's first camera; "no camera" for demos without one), for the first
  :data:`MAX_STRETCHES` removed stretches;
* the segmenter's notes (a stretch merged for the policy's chunk, ...).

Every other demo curated inside is one row of a sortable "show all" table (frames, removed,
share, the removed ranges with their times), no plot and no image: a page of 1000 demos stays
a few hundred kB, where a plot and four thumbnails each would make it tens of MB. A ``demo``
curation gets nothing, so its page is byte for byte what it was.
"""

from __future__ import annotations

import html
import logging
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from athena_ros.curation.segment import frame_utility
from athena_ros.curation.stretches import DemoFrames, Stretch, Timesteps, frame_map

log = logging.getLogger(__name__)

TOP_DEMOS = 12  # demos shown with their plot and thumbnails
MAX_STRETCHES = 4  # removed stretches of one demo with boundary thumbnails
MAX_POINTS = 600  # points of the utility line; longer demos are sampled evenly
# The plot: frame f's left edge is at x_of(f, T); frame t's value is drawn at its centre.
FW, FH, PAD_L, PAD_R, PAD_T, PAD_B = 720, 140, 48, 40, 8, 20
THUMB_SIZE = (96, 128)  # (H, W) decoded from a bag, as the report's thumbnails
# The frame rule of each method with per-timestep influence other than athena, whose rule is
# MII's (curation.methods: global is Eq. 2 over all rollouts, cupid its own task's only).
_METHOD_RULES = {"global": "global", "cupid": "local"}

CSS = """
section.demo-frames{margin:1em 0 1.4em;width:fit-content}
section.demo-frames h3{font-size:1em;margin:.3em 0}
svg.influence{background:#fafafa;border:1px solid #ddd}svg.influence rect.removed{fill:#f4b4ae}
.boundaries{display:flex;flex-wrap:wrap;gap:.8em;margin:.4em 0}
figure.stretch{margin:0;padding:.3em;border:1px solid #eee}figure.stretch img{margin-right:.2em;
border:1px solid #ddd}figure.stretch figcaption{font-size:12px;color:#555}
"""


def _e(value: Any) -> str:
    return html.escape(str(value), quote=True)


def frame_rule(method: str) -> str:
    """The segmenter's rule for ``method``'s frame utility (``segment.FRAME_RULES``)."""
    return _METHOD_RULES.get(method, "mii")


def load_timesteps(outcome: Any, result_dir: Path | str) -> None:
    """Set ``outcome.timestep_data`` from the file its ``timesteps`` names in ``result_dir``
    (a result read back from JSON), so its report can plot the influence again."""
    name = getattr(outcome, "timesteps", "")
    if name and getattr(outcome, "timestep_data", None) is None:
        outcome.timestep_data = Timesteps.load(Path(result_dir) / name)


def utilities(outcome: Any) -> dict[str, np.ndarray]:
    """demo id -> per-frame utility as the segmenter computed it; {} without the arrays."""
    ts = getattr(outcome, "timestep_data", None)
    if ts is None or not ts.ids:
        return {}
    return frame_utility(ts, list(ts.ids), frame_rule(outcome.method))


def taken(frames: DemoFrames) -> float:
    """Frames removed (segment) or weight taken away (weights) from one demo."""
    return float(np.sum(1.0 - frames.frame_weights()))


def x_of(frame: float, total: int) -> float:
    """x of frame boundary ``frame`` in a plot of ``total`` frames."""
    return PAD_L + (FW - PAD_L - PAD_R) * frame / max(total, 1)


def _seconds(stamps: np.ndarray | None, frame: int) -> float | None:
    if stamps is None or not len(stamps) or frame >= len(stamps):
        return None
    return (int(stamps[frame]) - int(stamps[0])) / 1e9


def _polyline(frames: np.ndarray, values: np.ndarray, lo: float, hi: float, total: int,
              cls: str, colour: str) -> str:
    span = hi - lo or 1.0
    ys = FH - PAD_B - (values - lo) / span * (FH - PAD_T - PAD_B)
    pts = " ".join(f"{x_of(f + 0.5, total):.1f},{y:.1f}"
                   for f, y in zip(frames, ys, strict=True))
    return (f'<polyline class="{cls}" fill="none" stroke="{colour}" stroke-width="1.2" '
            f'points="{pts}"/>')


def influence_svg(frames: DemoFrames, utility: np.ndarray | None,
                  stamps: np.ndarray | None = None) -> str:
    """The plot of one demo: removed stretches shaded, the frame utility, the weights."""
    total = frames.frames
    top, bottom = PAD_T, FH - PAD_B
    parts = []
    for s in frames.removed():
        x0, x1 = x_of(s.start, total), x_of(s.stop, total)
        parts.append(f'<rect class="removed" data-start="{s.start}" data-stop="{s.stop}" '
                     f'x="{x0:.2f}" y="{top}" width="{x1 - x0:.2f}" height="{bottom - top}">'
                     f"<title>{_e(_range_text(s, stamps))} removed</title></rect>")
    idx = np.unique(np.linspace(0, total - 1, min(total, MAX_POINTS)).round().astype(int))
    if utility is not None and len(utility) == total and np.isfinite(utility).all():
        u = np.asarray(utility, dtype=np.float64)
        lo, hi = min(float(u.min()), 0.0), max(float(u.max()), 0.0)
        zero = bottom - (0.0 - lo) / (hi - lo or 1.0) * (bottom - top)
        parts.append(f'<line class="zero" x1="{PAD_L}" x2="{FW - PAD_R}" y1="{zero:.1f}" '
                     f'y2="{zero:.1f}" stroke="#aaa" stroke-dasharray="3,3"/>')
        parts.append(_polyline(idx, u[idx], lo, hi, total, "utility", "#1f5fa8"))
        parts.append(f'<text x="{PAD_L - 4}" y="{top + 9}" text-anchor="end">{hi:.2g}</text>'
                     f'<text x="{PAD_L - 4}" y="{bottom}" text-anchor="end">{lo:.2g}</text>'
                     f'<text x="{PAD_L - 4}" y="{(top + bottom) / 2 + 3:.0f}" '
                     'text-anchor="end" fill="#1f5fa8">infl.</text>')
    else:
        parts.append(f'<text x="{PAD_L + 6}" y="{top + 14}" fill="#777">per-frame influence '
                     "not at hand (the result's timesteps file was not loaded)</text>")
    if frames.weights is not None:
        w = frames.frame_weights()
        parts.append(_polyline(idx, w[idx], 0.0, 1.0, total, "weights", "#17803d"))
        parts.append(f'<text x="{FW - PAD_R + 4}" y="{top + 9}" fill="#17803d">w 1</text>'
                     f'<text x="{FW - PAD_R + 4}" y="{bottom}" fill="#17803d">0</text>')
    end = _seconds(stamps, total - 1)
    parts.append(f'<text x="{PAD_L}" y="{FH - 5}">frame 0</text><text x="{FW - PAD_R}" '
                 f'y="{FH - 5}" text-anchor="end">{total} frames'
                 f'{f", {end:.2f} s" if end is not None else ""}</text>')
    return (f'<svg class="influence" width="{FW}" height="{FH}" viewBox="0 0 {FW} {FH}" '
            f'font-size="10" data-frames="{total}"><title>per-frame influence of '
            f'{_e(frames.episode_id)}; shaded: removed</title>{"".join(parts)}</svg>')


def _range_text(s: Stretch, stamps: np.ndarray | None) -> str:
    text = f"frames {s.start}-{s.stop - 1}"
    t0, t1 = _seconds(stamps, s.start), _seconds(stamps, s.stop - 1)
    return text + (f" ({t0:.2f}-{t1:.2f} s)" if t0 is not None and t1 is not None else "")


def boundary_images(episode: Any, indices: Sequence[int]) -> dict[int, np.ndarray]:
    """frame index -> the first camera's image nearest that frame's bag time; {} for an
    episode without cameras (or whose images cannot be read: thumbnails are decoration)."""
    if episode is None or not indices:
        return {}
    images = getattr(episode, "images", None) or {}
    if images:  # read with the episode, one per sample
        cam = images[sorted(images)[0]]
        return {i: cam[min(i, len(cam) - 1)] for i in indices}
    path = Path(getattr(episode, "path", ""))
    try:
        if (path / "metadata.yaml").is_file():
            stamps = np.asarray(episode.timestamps_ns, dtype=np.int64)
            return _bag_images(path, {i: int(stamps[i]) for i in indices})
        if path.suffix == ".hdf5" and path.is_file():
            return _hdf5_images(path, indices)
        return _lerobot_images(path, indices)
    except Exception as exc:  # never fail a report for a thumbnail
        log.info("no boundary thumbnails for %s: %s", path, exc)
    return {}


def _bag_images(path: Path, targets: Mapping[int, int]) -> dict[int, np.ndarray]:
    """One pass over the first camera's messages, keeping the nearest to each target time;
    only the chosen ones are decoded."""
    from rosbags.highlevel import AnyReader

    from athena_ros.episodes.observation import COMPRESSED_IMAGE_TYPE, IMAGE_TYPE, decode_image
    from athena_ros.episodes.writer import TYPESTORE

    best: dict[int, tuple[int, bytes]] = {}
    last = max(targets.values())
    with AnyReader([path], default_typestore=TYPESTORE) as reader:
        cams = sorted((c for c in reader.connections
                       if c.msgtype in (IMAGE_TYPE, COMPRESSED_IMAGE_TYPE)), key=lambda c: c.topic)
        if not cams:
            return {}
        conn = cams[0]
        for _, stamp, raw in reader.messages(connections=[conn]):
            for i, target in targets.items():
                if i not in best or abs(stamp - target) < best[i][0]:
                    best[i] = (abs(stamp - target), raw)
            if stamp > last:  # messages come in time order: later ones are only farther
                break
        return {i: decode_image(reader.deserialize(raw, conn.msgtype), conn.msgtype,
                                conn.topic, THUMB_SIZE) for i, (_, raw) in best.items()}


def _hdf5_images(path: Path, indices: Sequence[int]) -> dict[int, np.ndarray]:
    import h5py

    with h5py.File(path, "r") as f:
        group = f.get("/observations/images")
        if group is None or not len(group):
            return {}
        ds = group[sorted(group)[0]]
        return {i: np.asarray(ds[min(i, len(ds) - 1)]) for i in indices}


def _lerobot_images(path: Path, indices: Sequence[int]) -> dict[int, np.ndarray]:
    """From the first camera's video, decoded up to the last frame asked for."""
    from athena_ros.episodes.readers.lerobot.read import decode_video, episode_meta

    meta, ep = episode_meta(path)
    for video in ep.videos.values():
        _, frames = decode_video(video, meta.fps, THUMB_SIZE, str(path), limit=max(indices) + 1)
        return {i: frames[min(i, len(frames) - 1)] for i in indices} if frames else {}
    return {}


def _boundaries(frames: DemoFrames, episode: Any, thumb: Callable[[np.ndarray], str]) -> str:
    removed = frames.removed()[:MAX_STRETCHES]
    if not removed:
        return ""
    stamps = getattr(episode, "timestamps_ns", None)
    images = boundary_images(episode, sorted({f for s in removed for f in (s.start, s.stop - 1)}))
    if not images:
        why = "episode not read" if episode is None else "no camera in this demo"
        return f'<p class="muted no-camera">{why}: no thumbnails at the stretch boundaries</p>'
    figures = []
    for s in removed:
        imgs = "".join(
            f'<img class="boundary" data-edge="{edge}" data-frame="{f}" alt="frame {f}" '
            f'title="{edge}: frame {f}" width="{THUMB_SIZE[1]}" src="{thumb(images[f])}">'
            for edge, f in (("start", s.start), ("end", s.stop - 1)) if f in images)
        figures.append(f'<figure class="stretch" data-start="{s.start}" data-stop="{s.stop}">'
                       f"{imgs}<figcaption>{_e(_range_text(s, stamps))} removed: its first "
                       "(left) and last (right) frame</figcaption></figure>")
    more = len(frames.removed()) - len(removed)
    return (f'<div class="boundaries">{"".join(figures)}</div>'
            + (f'<p class="muted">{more} more removed stretches</p>' if more > 0 else ""))


def _summary(frames: DemoFrames, granularity: str) -> str:
    gone = taken(frames)
    share = 100 * gone / max(frames.frames, 1)
    if granularity == "weights":
        return f"weight {gone:.1f} of {frames.frames} frames taken away ({share:.1f}%)"
    n = len(frames.removed())
    return (f"{gone:.0f} of {frames.frames} frames removed ({share:.1f}%) in {n} "
            f"stretch{'es' if n != 1 else ''}")


def demo_section(k: int, frames: DemoFrames, task: str, episode: Any,
                 utility: np.ndarray | None, granularity: str,
                 thumb: Callable[[np.ndarray], str]) -> str:
    """One demo's influence over time with its boundary thumbnails and notes."""
    stamps = getattr(episode, "timestamps_ns", None)
    notes = "".join(f"<li>{_e(n)}</li>" for n in frames.notes)
    return (f'<section class="demo-frames" id="frames-{k}" data-id="{_e(frames.episode_id)}">'
            f"<h3>{_e(frames.episode_id)} ({_e(task)}): {_summary(frames, granularity)}</h3>"
            f"{influence_svg(frames, utility, stamps)}{_boundaries(frames, episode, thumb)}"
            + (f'<ul class="notes">{notes}</ul>' if notes else "") + "</section>")


def _all_rows(ranked: Sequence[DemoFrames], tasks: Mapping[str, str],
              episodes: Mapping[str, Any], shown: int) -> list[str]:
    rows = []
    for k, f in enumerate(ranked):
        name = _e(f.episode_id)
        link = f'<a href="#frames-{k}">{name}</a>' if k < shown else name
        stamps = getattr(episodes.get(f.episode_id), "timestamps_ns", None)
        ranges = "; ".join(_range_text(s, stamps) for s in f.removed()) or "-"
        gone = taken(f)
        rows.append(f'<tr data-id="{name}"><td>{link}</td><td>{_e(tasks.get(f.episode_id, ""))}'
                    f'</td><td class="num" data-v="{f.frames}">{f.frames}</td>'
                    f'<td class="num" data-v="{gone!r}">{gone:.1f}</td>'
                    f'<td class="num" data-v="{gone / max(f.frames, 1)!r}">'
                    f"{100 * gone / max(f.frames, 1):.1f}%</td><td>{_e(ranges)}</td></tr>")
    return rows


def frames_section(outcome: Any, episodes: Mapping[str, Any],
                   thumb: Callable[[np.ndarray], str]) -> str:
    """The report's "Inside the demos" section of ``outcome``; "" for a ``demo`` curation.
    ``thumb`` turns an (H, W, 3) uint8 image into an ``<img>`` source."""
    granularity = getattr(outcome, "granularity", "demo")
    by_id = frame_map(getattr(outcome, "frames", None))
    if granularity == "demo" or not by_id:
        return ""
    util = utilities(outcome)
    tasks = {d.episode_id: d.task for d in outcome.demos}
    # Most taken first; among equals the lowest mean utility (the most harmful) first.
    ranked = sorted(by_id.values(), key=lambda f: (-taken(f), float(np.mean(
        util[f.episode_id])) if f.episode_id in util and f.frames else 0.0, f.episode_id))
    shown = min(TOP_DEMOS, len(ranked))
    what = "weight taken away" if granularity == "weights" else "frames removed"
    sections = [demo_section(k, f, tasks.get(f.episode_id, ""), episodes.get(f.episode_id),
                             util.get(f.episode_id), granularity, thumb)
                for k, f in enumerate(ranked[:shown])]
    rule = frame_rule(outcome.method)
    headers = "".join(f"<th>{h}</th>" for h in ("episode", "task", "frames", what, "share",
                                                "removed stretches"))
    return (f'<h2 id="frames">Inside the demos ({_e(granularity)}): the {shown} of '
            f"{len(ranked)} demos with the most {what}</h2>"
            f'<p class="muted">Blue: each frame\'s influence (frame utility, rule {rule}: '
            "local and cross contributions scaled by their RMS over all demos; lower is more "
            "harmful); shaded: removed stretches"
            + ("; green: frame weights (right axis, 0 to 1)" if granularity == "weights" else "")
            + ". Thumbnails: the camera frame nearest each removed stretch's first and last "
            "frame.</p>" + "".join(sections)
            + f'<details id="frames-all"><summary>Show all {len(ranked)} demos</summary>'
            f'<table class="sortable frames-all"><thead><tr>{headers}</tr></thead><tbody>'
            + "".join(_all_rows(ranked, tasks, episodes, shown)) + "</tbody></table></details>")
