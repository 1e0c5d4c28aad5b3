"""``athena-ros pretrain``: build (or find) the multitask base of a pretraining recipe.

The base is content-keyed and cached (``athena_ros.policy.base``): this command prints its
key, directory and SHA-256, building it first when the cache does not hold it (``--rebuild``
builds it again, to check that the bytes come out the same). It runs on one torch thread at a
nice priority below the recorder.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
from pathlib import Path

#: Below the recorder and the robot (nice 0), as the finetuner node.
NICE = 10


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--recipe", type=Path, default=None,
                        help="pretraining recipe YAML (default config/pretrain.yaml)")
    parser.add_argument("--cache-dir", type=Path, default=None,
                        help="where bases are cached (default $ATHENA_ROS_CACHE/bases, else "
                        "~/.cache/athena_ros/bases)")
    parser.add_argument("--rebuild", action="store_true",
                        help="build the base again even when it is cached (replaces it)")
    parser.add_argument("--key", action="store_true",
                        help="print the recipe's key and whether it is cached; build nothing")


def _lower_priority(nice: int = NICE) -> None:
    """Raise this process's niceness to at least ``nice`` (training yields to the recorder)."""
    current = os.getpriority(os.PRIO_PROCESS, 0)
    if current < nice:
        os.setpriority(os.PRIO_PROCESS, 0, nice)


def run(args: argparse.Namespace) -> int:
    from athena_ros.policy.base import BaseError, build_base, cached, load_recipe

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        recipe = load_recipe(args.recipe)
    except BaseError as exc:
        print(f"athena-ros pretrain: {exc}")
        return 2
    if args.key:
        hit = cached(recipe, args.cache_dir)
        print(json.dumps({"key": recipe.key(), "recipe": str(recipe.path),
                          "cached": None if hit is None else str(hit.path)}, indent=2))
        return 0
    _lower_priority()
    base = build_base(recipe, args.cache_dir, rebuild=args.rebuild)
    print(json.dumps({"base": str(base.path), "key": base.key, "built": base.built,
                      "sha256": base.info["sha256"], "episodes": base.info["episodes"],
                      "build_seconds": base.info["build_seconds"]}, indent=2))
    return 0
