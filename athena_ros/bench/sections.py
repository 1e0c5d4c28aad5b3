"""RESULTS.md sections of benchmarks that have a full and a quick mode: one ``###`` part each.

A run writing its JSON to a mode's default path rewrites its ``## heading`` section with a part
per mode (full first): from the mode's JSON where it exists, else the part the file already
has, so a quick run does not erase the full results and vice versa, even from another work
tree; a run writing elsewhere (tests, experiments) renders only itself.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

from . import common

TITLES = {"full": "Full mode", "quick": "Quick mode (`--quick`)"}


def update_mode_sections(
    results: str | Path,
    heading: str,
    out: str | Path,
    defaults: dict[str, str],
    render: Callable[[dict[str, Any]], str],
    payload: dict[str, Any],
) -> None:
    """``defaults`` maps mode -> default JSON path; ``payload`` is this run's, written to
    ``out``."""
    own = Path(out).resolve()
    paths = {mode: Path(p).resolve() for mode, p in defaults.items()}
    if own not in paths.values():
        common.update_section(results, heading, render(payload))
        return
    parts = []
    for mode, path in paths.items():
        if path == own:
            data = payload
        elif path.exists():
            data = json.loads(path.read_text())
        else:  # another work tree's run: keep what the file already says for that mode
            if kept := _subsection(results, heading, TITLES.get(mode, mode)):
                parts.append(kept)
            continue
        parts.append(f"### {TITLES.get(mode, mode)}\n\n{render(data).strip()}\n")
    common.update_section(results, heading, "\n".join(parts))


def _subsection(results: str | Path, heading: str, title: str) -> str | None:
    """The ``### title`` part of the ``## heading`` section of ``results``, if it has one."""
    path = Path(results)
    text = path.read_text() if path.exists() else ""
    section = re.search(rf"^## {re.escape(heading)}\n(.*?)(?=^## |\Z)", text, re.S | re.M)
    if not section:
        return None
    part = re.search(rf"^### {re.escape(title)}\n.*?(?=^### |\Z)", section.group(1), re.S | re.M)
    return part.group(0).rstrip() + "\n" if part else None
