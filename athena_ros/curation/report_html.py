"""``<report>/index.html``: a curation a person can look at, one file that opens from disk.

Everything is inline (CSS, a few lines of vanilla JS, SVG plots, PNG thumbnails as base64
``data:`` URIs), so the file needs no server and loads nothing from anywhere. It holds, per
task, the demos ranked by score with kept or removed and the MII terms of Prop. 4.1 (local and
cross influence, their rank utilities ``u^c`` and ``u^all-c``, whose product is the score),
each with a small plot of its 14 action dimensions over time and a camera thumbnail where the
episode has cameras; the rollouts used with their labels and tasks; the skipped episodes with
their reasons and the warnings; the configuration, the checkpoint and the timings. Every table
sorts by a click on a column header. All text from episodes is HTML-escaped.
"""

from __future__ import annotations

import base64
import html
import io
import json
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from athena_ros.curation.report_frames import CSS as FRAMES_CSS
from athena_ros.curation.report_frames import frames_section

log = logging.getLogger(__name__)

#: Columns of the MII terms, in the order of Prop. 4.1.
COMPONENTS = ("local", "cross", "u_local", "u_cross", "athena_rank", "outlier_rank")
PLOT_W, PLOT_H, PLOT_POINTS = 180, 60, 90  # ~10 kB of SVG a demo
THUMB_H, THUMB_W = 48, 64

CSS = """
body{font:14px system-ui,sans-serif;margin:1.5em;color:#222;max-width:1200px}
h1{font-size:1.4em}h2{font-size:1.15em;margin-top:1.6em;border-bottom:1px solid #ccc}
table{border-collapse:collapse;margin:.5em 0}td,th{padding:3px 8px;border-bottom:1px solid #eee;
text-align:left;vertical-align:middle}th{background:#f4f4f4;cursor:pointer;user-select:none}
th[data-order=asc]::after{content:" \\25B2"}th[data-order=desc]::after{content:" \\25BC"}
tr.kept td.state{color:#17803d;font-weight:600}tr.removed td.state{color:#b42318;font-weight:600}
tr.removed{background:#fff5f5}td.num{text-align:right;font-variant-numeric:tabular-nums}
pre{background:#f7f7f7;padding:.6em;overflow:auto;max-height:24em}.muted{color:#777}
svg.traj{background:#fafafa;border:1px solid #ddd}img.thumb{border:1px solid #ddd}
"""

# Sorts the rows of a table.sortable by the clicked column: numbers by value (data-v when the
# cell has it), text alphabetically; a second click reverses.
JS = """
function sortTable(th){
  const table=th.closest('table'), body=table.tBodies[0], col=th.cellIndex;
  const asc=th.dataset.order!=='asc';
  table.querySelectorAll('th').forEach(h=>{delete h.dataset.order;});
  th.dataset.order=asc?'asc':'desc';
  const key=r=>{const c=r.cells[col];const v=c.dataset.v!==undefined?c.dataset.v:c.textContent;
    const n=parseFloat(v);return isNaN(n)?v.toLowerCase():n;};
  const rows=Array.from(body.rows);
  rows.sort((a,b)=>{const x=key(a),y=key(b);const c=x<y?-1:x>y?1:0;return asc?c:-c;});
  rows.forEach(r=>body.appendChild(r));
}
document.querySelectorAll('table.sortable th').forEach(th=>
  th.addEventListener('click',()=>sortTable(th)));
"""


def _e(value: Any) -> str:
    return html.escape(str(value), quote=True)


def action_svg(actions: np.ndarray) -> str:
    """An inline SVG of the (T, 14) actions over time, one line per dimension, one y range."""
    a = np.asarray(actions, dtype=np.float64)
    if a.ndim != 2 or not len(a) or not np.isfinite(a).all():
        return '<span class="muted">no actions</span>'
    idx = np.unique(np.linspace(0, len(a) - 1, min(len(a), PLOT_POINTS)).round().astype(int))
    a = a[idx]
    lo, hi = float(a.min()), float(a.max())
    span = hi - lo or 1.0
    xs = np.linspace(1, PLOT_W - 1, len(a))
    lines = []
    for k in range(a.shape[1]):
        ys = PLOT_H - 1 - (a[:, k] - lo) / span * (PLOT_H - 2)
        pts = " ".join(f"{x:.1f},{y:.1f}" for x, y in zip(xs, ys, strict=True))
        hue = int(360 * k / a.shape[1])
        lines.append(f'<polyline fill="none" stroke="hsl({hue},70%,45%)" stroke-width="1" '
                     f'points="{pts}"/>')
    return (f'<svg class="traj" width="{PLOT_W}" height="{PLOT_H}" viewBox="0 0 {PLOT_W} '
            f'{PLOT_H}"><title>actions, {len(actions)} '
            f'samples, range [{lo:.3g}, {hi:.3g}]</title>{"".join(lines)}</svg>')


def png_data_uri(pixels: np.ndarray) -> str:
    """A base64 ``data:image/png`` URI of an (H, W, 3) uint8 image, shrunk to a thumbnail."""
    from PIL import Image

    img = Image.fromarray(np.ascontiguousarray(pixels, dtype=np.uint8), mode="RGB")
    img.thumbnail((THUMB_W * 2, THUMB_H * 2))
    buf = io.BytesIO()
    img.save(buf, format="PNG", optimize=True)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def first_frame(episode: Any) -> np.ndarray | None:
    """A frame of the episode's first camera: from the images read with it, else the first
    image message of its bag, the first frame of its HDF5 file or of its LeRobot video."""
    images = getattr(episode, "images", None) or {}
    if images:
        frames = images[sorted(images)[0]]
        return frames[len(frames) // 2]
    path = Path(getattr(episode, "path", ""))
    try:
        if (path / "metadata.yaml").is_file():
            return _bag_frame(path)
        if path.suffix == ".hdf5" and path.is_file():
            return _hdf5_frame(path)
        from athena_ros.episodes.readers.lerobot.read import first_frame as lerobot_frame

        return lerobot_frame(path)
    except Exception as exc:  # a thumbnail is decoration: never fail a report for one
        log.info("no thumbnail for %s: %s", path, exc)
    return None


def _bag_frame(path: Path) -> np.ndarray | None:
    from rosbags.highlevel import AnyReader

    from athena_ros.episodes.observation import (
        COMPRESSED_IMAGE_TYPE,
        IMAGE_TYPE,
        decode_image,
    )
    from athena_ros.episodes.writer import TYPESTORE

    with AnyReader([path], default_typestore=TYPESTORE) as reader:
        cams = sorted((c for c in reader.connections
                       if c.msgtype in (IMAGE_TYPE, COMPRESSED_IMAGE_TYPE)),
                      key=lambda c: c.topic)
        for conn, _, raw in reader.messages(connections=cams[:1]):
            return decode_image(reader.deserialize(raw, conn.msgtype), conn.msgtype,
                                conn.topic, (THUMB_H * 2, THUMB_W * 2))
    return None


def _hdf5_frame(path: Path) -> np.ndarray | None:
    import h5py

    with h5py.File(path, "r") as f:
        group = f.get("/observations/images")
        if group is None or not len(group):
            return None
        ds = group[sorted(group)[0]]
        return np.asarray(ds[len(ds) // 2])


def _table(headers: Sequence[str], rows: Sequence[str], cls: str = "sortable") -> str:
    head = "".join(f"<th>{_e(h)}</th>" for h in headers)
    return (f'<table class="{cls}"><thead><tr>{head}</tr></thead><tbody>{"".join(rows)}'
            "</tbody></table>")


def _num(value: Any, fmt: str = "{:.4g}") -> str:
    if value is None or value == "":
        return '<td class="num" data-v="">-</td>'
    return f'<td class="num" data-v="{float(value)!r}">{fmt.format(float(value))}</td>'


def _demo_rows(demos: Sequence[Any], episodes: Mapping[str, Any],
               components: Sequence[str]) -> list[str]:
    rows = []
    ranked = sorted(demos, key=lambda d: -d.score)
    for rank, d in enumerate(ranked, 1):
        ep = episodes.get(d.episode_id)
        comps = getattr(d, "components", None) or {}
        frame = first_frame(ep) if ep is not None else None
        thumb = (f'<img class="thumb" alt="camera" width="{THUMB_W}" src="{png_data_uri(frame)}">'
                 if frame is not None else '<span class="muted">no camera</span>')
        plot = action_svg(ep.actions) if ep is not None else '<span class="muted">-</span>'
        state = "kept" if d.kept else "removed"
        rows.append(
            f'<tr class="{state}" data-id="{_e(d.episode_id)}"><td class="num" data-v="{rank}">'
            f"{rank}</td><td>{_e(d.episode_id)}</td>{_num(d.score)}"
            f'<td class="state">{state}</td>'
            + "".join(_num(comps.get(c)) for c in components)
            + _num(ep.length if ep is not None else None, "{:.0f}")
            + f"<td>{plot}</td><td>{thumb}</td></tr>")
    return rows


def _episodes(outcome: Any) -> dict[str, Any]:
    """The outcome's episodes by id; read again from its dataset when it came from JSON."""
    episodes = {e.episode_id: e for e in getattr(outcome, "episodes", None) or []}
    source = getattr(outcome, "source", "")
    if episodes or not source or not Path(source).is_dir():
        return episodes
    from athena_ros.episodes.reader import load_episodes
    from athena_ros.episodes.source import SourceReading, mapping_for_reading

    try:  # with the mapping that read them for the scores
        mapping = mapping_for_reading(SourceReading.from_dict(
            getattr(outcome, "source_reading", None)), None, source)
        read, _ = load_episodes(source, [d.episode_id for d in outcome.demos], mapping=mapping)
    except Exception as exc:  # the plots are optional; the scores are in the outcome
        log.info("report: cannot read %s again for the plots: %s", source, exc)
        return {}
    return {e.episode_id: e for e in read}


def _coverage(report: Mapping[str, Any]) -> str:
    """The policy's coverage by the influence features (influence.coverage): the share, each
    module type's, and what is not projected; '' for a method without features."""
    if not report:
        return ""
    rows = [f"<tr><td>{_e(t)}</td>{_num(r['projected'], '{:.0f}')}{_num(r['total'], '{:.0f}')}"
            f"{_num(100 * r['projected'] / max(1, r['total']), '{:.1f}')}</tr>"
            for t, r in report.get("by_type", {}).items()]
    missing = report.get("not_projected", [])
    warn = report.get("warning", "")
    return (f"<h2>Policy coverage: {100 * report.get('share', 0):.2f}% of "
            f"{report.get('total', 0)} parameters projected</h2>"
            + (f'<p class="warn"><strong>{_e(warn)}</strong></p>' if warn else "")
            + _table(["module type", "projected", "parameters", "%"], rows)
            + f"<p>Not projected ({len(missing)}): "
            + (_e(", ".join(missing)) if missing else "none") + "</p>")


def _provenance(outcome: Any) -> str:
    """How the data was read and by which policy (the outcome's ``source_reading`` and
    ``adapter``), as one line."""
    reading = getattr(outcome, "source_reading", None) or {}
    adapter = getattr(outcome, "adapter", None) or {}
    if not reading and not adapter:
        return ""
    policy = adapter.get("spec") or "our flow-matching policy"
    if adapter.get("class"):
        policy += f" ({adapter['class']})"
    return (f'<p class="provenance">Read as <strong>{_e(reading.get("format") or "?")}</strong>'
            f' with mapping <code>{_e(reading.get("mapping") or "?")}</code> (content '
            f'<code>{_e(reading.get("mapping_hash") or "?")}</code>); policy '
            f'{_e(policy)}.</p>')


def render(outcome: Any) -> str:
    """The whole report page of ``outcome`` (a :class:`~athena_ros.curation.job.CurationOutcome`
    or one read back from its JSON)."""
    episodes = _episodes(outcome)
    # The MII terms some demo has (none for the baselines, no cross term with one task).
    components = [c for c in COMPONENTS
                  if any(c in (getattr(d, "components", None) or {}) for d in outcome.demos)]
    headers = ["rank", "episode", "score", "state", *components, "length", "actions", "camera"]
    parts = [f"<h1>Curation of {_e(outcome.dataset)}: {_e(outcome.method)}, ratio "
             f"{outcome.ratio:g}</h1>",
             f"<p>Kept {len(outcome.kept_ids)} of {len(outcome.demos)} demos; "
             f"{outcome.rollouts_used} labeled rollouts used; checkpoint "
             f"<code>{_e(outcome.checkpoint_id or 'none')}</code>; {outcome.seconds:.1f} s."
             f"</p>{_provenance(outcome)}<p class=\"muted\">Scores: higher is kept first. "
             "MII (Prop. 4.1): score = u_local x u_cross, the rank utilities of the local "
             "(own task) and cross (other tasks) influence. Click a column header to sort.</p>"]
    for task in sorted(outcome.tasks):
        counts = outcome.tasks[task]
        demos = [d for d in outcome.demos if d.task == task]
        parts.append(f'<h2 id="task-{_e(task)}">Task {_e(task)}: kept {counts["kept"]} of '
                     f'{counts["total"]}</h2>')
        parts.append(_table(headers, _demo_rows(demos, episodes, components)).replace(
            '<table class="sortable">', f'<table class="sortable demos" data-task="{_e(task)}">'))
    # segment / weights: each demo's influence over time ("" for a demo curation)
    inside = frames_section(outcome, episodes, png_data_uri)
    parts.append(inside)
    rollouts = getattr(outcome, "rollouts", None) or []
    parts.append(f"<h2>Rollouts used ({len(rollouts) or outcome.rollouts_used})</h2>")
    parts.append(_table(["rollout", "task", "label"], [
        f"<tr><td>{_e(r.get('episode_id'))}</td><td>{_e(r.get('task'))}</td>"
        f"<td>{_e(r.get('label'))}</td></tr>" for r in rollouts])
        if rollouts else '<p class="muted">none</p>')
    parts.append(_coverage(getattr(outcome, "coverage", None) or {}))
    for title, items in (("Skipped episodes", outcome.skipped), ("Warnings", outcome.warnings)):
        parts.append(f"<h2>{title} ({len(items)})</h2>")
        parts.append("<ul>" + "".join(f"<li>{_e(s)}</li>" for s in items) + "</ul>"
                     if items else '<p class="muted">none</p>')
    timings = {**(getattr(outcome, "timings", None) or {}), "job": outcome.seconds}
    parts.append("<h2>Timings</h2>" + _table(["stage", "seconds"], [
        f"<tr><td>{_e(k)}</td>{_num(v, '{:.3f}')}</tr>" for k, v in timings.items()]))
    config = {"method": outcome.method, "ratio": outcome.ratio,
              "checkpoint_id": outcome.checkpoint_id, "dataset": outcome.dataset,
              "source": getattr(outcome, "source", ""), "featurized": outcome.featurized,
              "influence": getattr(outcome, "config", None) or {}}
    parts.append("<h2>Configuration</h2><pre>" + _e(json.dumps(config, indent=1, default=str))
                 + "</pre>")
    css = CSS + (FRAMES_CSS if inside else "")  # a demo curation's page as it always was
    return ("<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>athena_ros curation: {_e(outcome.dataset)}</title><style>{css}</style>"
            f"</head><body>{''.join(parts)}<script>{JS}</script></body></html>\n")
