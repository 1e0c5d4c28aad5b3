"""``athena-ros inspect PATH``: what a bag, an HDF5 episode, a dataset or a LeRobot dataset
holds (:mod:`athena_ros.episodes.inspect`)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("path", type=Path, metavar="PATH",
                        help="a bag directory, an episode_N.hdf5 file, a dataset directory or "
                        "a LeRobot dataset root (meta/info.json)")
    parser.add_argument("--tolerance-ms", type=float, default=30.0,
                        help="a synchronized message older than this is counted late")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    from athena_ros.episodes.errors import EpisodeError
    from athena_ros.episodes.inspect import format_report, inspect_path

    try:
        report = inspect_path(args.path, args.tolerance_ms)
    except (EpisodeError, OSError, ValueError) as exc:
        print(f"athena-ros inspect: {exc}")
        return 1
    report["tolerance_ms"] = args.tolerance_ms
    print(json.dumps(report, indent=1) if args.json else format_report(report))
    return 0
