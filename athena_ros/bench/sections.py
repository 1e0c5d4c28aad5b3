"""RESULTS.md sections of benchmarks that have a full and a quick mode: one ``###`` part each.

A run writing its JSON to a mode's default path rewrites its ``## heading`` section with a part
per mode whose JSON exists (full first), so a quick run does not erase the full results and
vice versa; a run writing elsewhere (tests, experiments) renders only itself.
"""

from __future__ import annotations

import json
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
        else:
            continue
        parts.append(f"### {TITLES.get(mode, mode)}\n\n{render(data).strip()}\n")
    common.update_section(results, heading, "\n".join(parts))
