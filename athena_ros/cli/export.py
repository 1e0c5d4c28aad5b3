"""``athena-ros export RESULT.json --to DIR --format rosbag2|lerobot|list``: the curated subset
in the form a user's trainer reads (:mod:`athena_ros.curation.export`); of a segment or weights
result, each kept stretch as a new episode and the frame weights beside them."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from athena_ros.curation.export import FORMATS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("result", type=Path, metavar="RESULT.json",
                        help="a curation result (curate --out, or <report>/curation_<m>.json)")
    parser.add_argument("--to", type=Path, required=True, help="the directory to create")
    parser.add_argument("--format", choices=FORMATS, default="rosbag2",
                        help="rosbag2: the kept bags hard-linked; lerobot: a LeRobot v3.0 "
                        "dataset; list: the kept ids (and LeRobot indices)")
    parser.add_argument("--bags", type=Path, default=None,
                        help="the source dataset (default: the one the result names)")
    parser.add_argument("--mapping", default=None,
                        help="topic mapping to read the source with (default: the one the "
                        "curation read it with, which the result names; another is refused)")
    parser.add_argument("--rollouts", action="store_true",
                        help="also export the labeled rollouts the curation used")
    parser.add_argument("--min-frames", type=int, default=None,
                        help="segment/weights results: the shortest kept stretch exported, a "
                        "shorter one is dropped with a note (default: the chunk H of "
                        "--checkpoint's policy, else of the default policy, 20)")
    parser.add_argument("--checkpoint", type=Path, default=None,
                        help="the policy checkpoint whose chunk H is --min-frames' default")
    parser.add_argument("--cameras", default=None,
                        help="lerobot: comma-separated cameras to export (default: every "
                        "camera of the mapping the episodes have; '' for none)")


def run(args: argparse.Namespace) -> int:
    from athena_ros.curation.export import ExportError, export
    from athena_ros.curation.trim import default_min_frames
    from athena_ros.episodes.errors import EpisodeError
    from athena_ros.policy.checkpoint import CheckpointError

    cameras = None if args.cameras is None else [c for c in args.cameras.split(",") if c]
    try:
        min_frames = args.min_frames
        if min_frames is None and args.checkpoint is not None:
            min_frames = default_min_frames(args.checkpoint)
        summary = export(args.result, args.to, args.format, args.bags,
                         args.mapping, args.rollouts, cameras, min_frames)
    except (ExportError, EpisodeError, ValueError, OSError, CheckpointError) as exc:
        print(f"athena-ros export: {exc}; nothing was exported")
        return 1
    print(json.dumps(summary))
    return 0
