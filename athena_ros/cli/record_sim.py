"""``athena-ros record-sim``: scripted simulator demonstrations written as episode bags
(:mod:`athena_ros.sim.record`)."""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from athena_ros.sim.record import ALL_TASKS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--tasks", nargs="+", default=list(ALL_TASKS), help="task names")
    parser.add_argument("--episodes", type=int, default=None,
                        help="episodes per task (required without --recipe)")
    parser.add_argument("--recipe", default=None, metavar="YAML",
                        help="record a recipe instead: its tasks, episodes, mix and seed "
                        "(config/sim_pool_multitask.yaml, config/sim_pretrain.yaml)")
    parser.add_argument("--out", type=Path, required=True, help="dataset directory bags/<name>")
    parser.add_argument(
        "--mix", default=None, help="defect mix YAML (e.g. config/sim_tasks.yaml); default clean"
    )
    parser.add_argument("--seed", type=int, default=0, help="dataset seed (episode seeds, order)")
    parser.add_argument(
        "--cameras", nargs="*", default=None, metavar="CAM",
        help="also record these simulator cameras (no names: all of cam_high, cam_left_wrist, "
        "cam_right_wrist), for training a policy with --obs images",
    )
    parser.add_argument("--image-size", default="24x32",
                        help="HxW the recorded camera frames are downsampled to")


def run(args: argparse.Namespace) -> int:
    from athena_ros.sim.record import parse_size, record_dataset, record_recipe

    logging.basicConfig(level=logging.WARNING)
    try:
        size = parse_size(args.image_size)
        if args.recipe:
            summary = record_recipe(args.out, args.recipe, args.cameras, size)
        elif args.episodes is None:
            raise ValueError("--episodes is required (or --recipe)")
        else:
            summary = record_dataset(args.out, args.tasks, args.episodes, args.mix, args.seed,
                                     args.cameras, size)
    except (ValueError, FileNotFoundError) as exc:
        print(f"record-sim: {exc}")
        return 2
    print(json.dumps(summary, indent=2))
    return 0
