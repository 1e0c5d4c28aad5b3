"""Writing a curation's report files so that crashes and concurrent runs never tear them.

The files of one report (``curation_<method>.json``, its plots and ``index.html``) are written
under an exclusive lock of the report directory (``.curation_<method>.lock``, an
``fcntl.flock`` that the kernel releases if the writer dies), each replaced atomically
(:func:`athena_ros.atomic.write_atomic`), the result JSON last. Two runs writing the
same report at once therefore leave the set of one of them; a run killed midway leaves each
file old or new, never partial, and a rerun rewrites them. A full disk is a
:class:`CurationError` naming the file; the files not yet replaced keep their old contents.
"""

from __future__ import annotations

import errno
import io
import json
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from athena_ros.atomic import clean_temporaries, locked, write_atomic
from athena_ros.curation.report_html import render as render_html
from athena_ros.curation.usable import CurationError

if TYPE_CHECKING:
    from athena_ros.curation.job import CurationOutcome


def figure_bytes(fig: Any, dpi: int = 100) -> bytes:
    """A matplotlib figure as PNG bytes (the figure is closed)."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    return buf.getvalue()


def write_files(lock_file: Path, files: Sequence[tuple[Path, str | bytes]]) -> None:
    """Replace each ``(path, data)`` atomically, in order, holding ``lock_file``."""
    try:
        clean_temporaries(lock_file.parent)
        with locked(lock_file):
            for path, data in files:
                write_atomic(path, data, f"report.{path.name}")
    except OSError as exc:
        full = exc.errno in (errno.ENOSPC, errno.EDQUOT)
        raise CurationError(
            f"cannot write the curation report in {lock_file.parent}: {exc.strerror or exc}"
            f"{' (free space and run again)' if full else ''}; files not yet written keep "
            "their earlier contents") from None


def write_report(outcome: CurationOutcome, out_dir: Path | str) -> dict[str, Path]:
    """``curation_<method>.json`` plus PNG plots of scores per task and demos kept per task
    and, when the method gave them, every demo's per-timestep contributions
    (``curation_<method>_timesteps.npz``, named in the result's ``timesteps``), each replaced
    atomically, under a lock, the JSON last (:func:`write_files`)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = f"curation_{outcome.method}"
    paths = {"json": out_dir / f"{stem}.json"}

    tasks = sorted(outcome.tasks)
    fig, ax = plt.subplots(figsize=(max(4, 1.6 * len(tasks)), 3.5))
    for k, task in enumerate(tasks):
        rows = [d for d in outcome.demos if d.task == task]
        jitter = np.linspace(-0.2, 0.2, max(len(rows), 1))
        for x, d in zip(jitter, rows, strict=False):
            ax.scatter(k + x, d.score, c="tab:green" if d.kept else "tab:red", s=14)
    ax.set_xticks(range(len(tasks)), tasks, rotation=20)
    ax.set_ylabel(f"{outcome.method} score")
    ax.set_title(f"{outcome.dataset}: scores per task (green kept, red removed)")
    fig.tight_layout()
    paths["scores_png"] = out_dir / f"{stem}_scores.png"
    scores_png = figure_bytes(fig)

    fig, ax = plt.subplots(figsize=(max(4, 1.6 * len(tasks)), 3.0))
    totals = [outcome.tasks[t]["total"] for t in tasks]
    kept = [outcome.tasks[t]["kept"] for t in tasks]
    ax.bar(tasks, totals, color="lightgray", label="total")
    ax.bar(tasks, kept, color="tab:blue", label="kept")
    ax.set_ylabel("demos")
    ax.set_title(f"demos kept per task ({outcome.method}, ratio {outcome.ratio:g})")
    ax.legend()
    fig.tight_layout()
    paths["kept_png"] = out_dir / f"{stem}_kept.png"
    paths["html"] = out_dir / "index.html"
    files = [(paths["scores_png"], scores_png), (paths["kept_png"], figure_bytes(fig))]
    if outcome.timestep_data is not None:  # every demo's per-timestep contributions
        paths["timesteps"] = out_dir / f"{stem}_timesteps.npz"
        outcome.timesteps = paths["timesteps"].name  # beside the result, named by it
        buf = io.BytesIO()
        outcome.timestep_data.save(buf)
        files.append((paths["timesteps"], buf.getvalue()))
    write_files(out_dir / f".{stem}.lock", [
        *files, (paths["html"], render_html(outcome)),
        (paths["json"], json.dumps(outcome.to_dict(), indent=2))])  # the result last
    return paths
