"""``athena-ros curate``: bag-replay curation offline, the same core as the curator node.

The flags are the fields of :class:`~athena_ros.curation.request.CurationRequest`, plus
``--config``, ``--threads`` and ``--publish``; :func:`~athena_ros.curation.launch.run_curation`
does the work. ``--publish`` puts the result on a live ROS graph through
:mod:`athena_ros.nodes.publish`; without it nothing imports rclpy.
"""

from __future__ import annotations

import argparse
import logging
import os
from pathlib import Path

from athena_ros.curation.request import add_arguments as add_request_arguments


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_request_arguments(parser)
    parser.add_argument("--config", type=Path, default=None,
                        help="influence config YAML (default: config/influence.yaml if present)")
    parser.add_argument("--publish", action="store_true",
                        help="also publish the result on /athena/retained_demos (live graph)")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch threads per process (1: leaves the other core of a "
                        "2-core machine to the robot and recorder)")


def run(args: argparse.Namespace) -> int:
    import torch

    from athena_ros.curation.launch import load_config, run_curation
    from athena_ros.curation.request import CurationRequest
    from athena_ros.curation.usable import CurationError
    from athena_ros.influence import distributed

    torch.set_num_threads(max(1, args.threads))
    rank = int(os.environ.get("RANK", "0"))
    tag = f"[rank {rank}] " if distributed.launched() else ""
    logging.basicConfig(level=logging.INFO if rank == 0 else logging.WARNING,
                        format=f"%(levelname)s {tag}%(name)s: %(message)s")
    try:
        done = run_curation(CurationRequest.from_namespace(args), load_config(args.config))
    except (CurationError, ValueError) as exc:
        print(f"athena-ros curate: {exc}")
        return 1
    if done is None:
        return 0  # a torchrun rank other than 0: rank 0 wrote the report
    outcome, report = done.outcome, done.report
    for task, counts in outcome.tasks.items():
        print(f"{task}: kept {counts['kept']} of {counts['total']}")
    for reason in outcome.skipped:
        print(f"skipped {reason}")
    for d in (d for d in outcome.demos if d.flagged):
        print(f"flagged {d.episode_id} ({'kept' if d.kept else 'removed'}): {d.flagged} "
              "(--exclude-flagged leaves it out)")
    if outcome.frames:
        print(_frames_summary(outcome.granularity, outcome.frames))
    print(f"result: {report['json']}\nplots: {report['scores_png']}, {report['kept_png']}")
    if "timesteps" in report:
        print(f"per-timestep influence: {report['timesteps']}")
    if args.publish:
        from athena_ros.nodes.publish import publish_result

        publish_result(outcome, result_file=str(report["json"]))
        print("published on /athena/retained_demos")
    return 0


def _frames_summary(granularity: str, frames: list[dict]) -> str:
    """One line: the frames (or the frame weight) a segment (weights) curation took away."""
    from athena_ros.curation.stretches import frame_map

    demos = frame_map(frames).values()
    total = sum(f.frames for f in demos)
    if granularity == "weights":
        taken = sum(float((1 - f.frame_weights()).sum()) for f in demos)
        return f"weights: {taken:.1f} of {total} frames' weight taken away"
    removed = [s for f in demos for s in f.removed()]
    return (f"segment: removed {sum(s.length for s in removed)} of {total} frames in "
            f"{len(removed)} stretches of {sum(1 for f in demos if f.removed())} demos")
