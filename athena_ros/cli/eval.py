"""``athena-ros eval``: success per task of a checkpoint in the simulator (95% Wilson CI).

``--adapter`` runs a plug-in policy (its adapter's ``act``) instead of ours, so that with
``--save-rollouts`` the user's own policy produces the labeled rollouts ATHENA scores against.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
from pathlib import Path

from athena_ros.sim.record import ALL_TASKS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", type=Path, required=True, help="checkpoint directory")
    parser.add_argument("--adapter", default=None,
                        help="plug-in policy (package.module:factory or an athena_ros.adapters "
                        "entry point) whose act(observation) -> action chunk runs the "
                        "checkpoint instead of our policy")
    parser.add_argument("--tasks", nargs="+", default=list(ALL_TASKS))
    parser.add_argument("--episodes", type=int, required=True, help="rollouts per task")
    parser.add_argument(
        "--seed",
        type=int,
        default=0,
        help="episode i starts from seed + i (demo seeds start at 1,000,000)",
    )
    parser.add_argument("--workers", type=int, default=2, help="rollout processes")
    parser.add_argument(
        "--execute", type=int, default=None, help="override the checkpoint's execution horizon"
    )
    parser.add_argument(
        "--save-rollouts",
        type=Path,
        default=None,
        help="dataset directory for the rollouts as labeled episode bags (kind rollout)",
    )
    parser.add_argument(
        "--batch",
        type=int,
        default=1,
        help="episodes of a task run in lockstep, chunks sampled in one batch (faster on CPU; "
        "not with --save-rollouts)",
    )
    parser.add_argument("--json", type=Path, default=None, help="also write the result here")
    parser.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")  # a vision checkpoint renders headless cameras
    from athena_ros.influence.plugins import PluginError, load_actor
    from athena_ros.policy.evaluate import evaluate

    logging.basicConfig(level=logging.WARNING)
    if args.batch > 1 and args.save_rollouts is not None:
        raise SystemExit("eval: --batch > 1 does not save rollouts; drop --save-rollouts or "
                         "use --batch 1")
    try:
        result = _evaluate(evaluate, args, load_actor)
    except PluginError as exc:
        print(f"athena-ros eval: {exc}")
        return 1
    text = json.dumps(result, indent=2)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text + "\n")
    print(text)
    return 0


def _evaluate(evaluate, args: argparse.Namespace, loader) -> dict:
    return evaluate(
        args.checkpoint,
        args.tasks,
        args.episodes,
        seed=args.seed,
        workers=args.workers,
        save_rollouts=args.save_rollouts,
        progress=not args.no_progress,
        execute=args.execute,
        batch=args.batch,
        adapter=args.adapter,
        loader=loader if args.adapter else None,
    )
