"""Shared benchmark plumbing: measurement subprocesses, JSON output, RESULTS.md sections.

Peak memory is the peak resident set size (``resource.getrusage(RUSAGE_SELF).ru_maxrss``) of a
fresh Python process that runs one configuration; ``incremental`` subtracts the RSS the
process had after its set-up (model, data), before the measured computation. Unlike
tracemalloc, this sees torch's and BLAS's allocations.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import logging
import os
import platform
import re
import resource
import shlex
import subprocess
import sys
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)

RESULTS_HEADER = (
    "# athena_ros results\n\n"
    "Benchmark and experiment results. Each section is written by the command named in it;\n"
    "sections are delimited by their `## ` headings.\n"
)


def add_common_arguments(parser: argparse.ArgumentParser, name: str) -> None:
    parser.add_argument("--out", default=f"build/bench/{name}.json", help="JSON result path.")
    parser.add_argument("--results", default="RESULTS.md",
                        help="Markdown file whose section this benchmark rewrites ('' = none).")
    parser.add_argument("--quick", action="store_true", help="Tiny configuration (seconds).")


def current_rss_kb() -> int:
    """Resident set size now, in KiB (Linux /proc)."""
    with open("/proc/self/statm") as fh:
        pages = int(fh.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") // 1024


def peak_rss_kb() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def run_worker(module: str, spec: dict[str, Any], timeout: float | None = None) -> dict[str, Any]:
    """Run ``python -m module --worker JSON`` in a fresh process; return its last JSON line."""
    cmd = [sys.executable, "-m", module, "--worker", json.dumps(spec)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    if proc.returncode != 0:
        raise RuntimeError(f"benchmark worker {spec} failed:\n{proc.stderr[-4000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def machine() -> str:
    return f"{os.cpu_count()}-core CPU ({platform.processor() or platform.machine()}), no GPU"


def command_line() -> str:
    """The invoking command as ``athena-ros ARGS`` (also under ``python -m athena_ros.cli``)."""
    return " ".join(["athena-ros", *(shlex.quote(a) for a in sys.argv[1:])])


def write_json(path: str | Path, payload: dict[str, Any]) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(payload, indent=1, sort_keys=True) + "\n")
    logger.info("wrote %s", path)


def header(command: str) -> dict[str, str]:
    return {
        "command": command,
        "machine": machine(),
        "date": dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
    }


def update_section(path: str | Path, heading: str, body: str) -> None:
    """Replace (or append) the ``## heading`` section of a markdown file with ``body``."""
    path = Path(path)
    text = path.read_text() if path.exists() else RESULTS_HEADER
    section = f"## {heading}\n\n{body.strip()}\n"
    pattern = re.compile(rf"^## {re.escape(heading)}\n.*?(?=^## |\Z)", re.S | re.M)
    if pattern.search(text):
        text = pattern.sub(lambda _: section + "\n", text, count=1).rstrip() + "\n"
    else:
        text = text.rstrip() + "\n\n" + section
    path.write_text(text)
    logger.info("updated section %r of %s", heading, path)


def update_subsection(path: str | Path, heading: str, subheading: str, body: str) -> None:
    """Replace (or append) the ``### subheading`` part of the ``## heading`` section."""
    path = Path(path)
    text = path.read_text() if path.exists() else ""
    found = re.search(rf"^## {re.escape(heading)}\n(.*?)(?=^## |\Z)", text, re.S | re.M)
    current = found.group(1) if found else ""
    sub = f"### {subheading}\n\n{body.strip()}\n"
    pattern = re.compile(rf"^### {re.escape(subheading)}\n.*?(?=^### |\Z)", re.S | re.M)
    if pattern.search(current):
        current = pattern.sub(lambda _: sub + "\n", current, count=1)
    else:
        current = current.rstrip() + "\n\n" + sub
    update_section(path, heading, current)


def markdown_table(headers: list[str], rows: list[list[Any]]) -> str:
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def cpu_seconds() -> float:
    """CPU seconds of this process and its finished children."""
    own, kids = (resource.getrusage(w) for w in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN))
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime
