"""`athena-ros experts`: success of the scripted experts per task over seeds 0..N-1."""

from __future__ import annotations

import argparse
import json


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--tasks", nargs="+", default=None, help="tasks (default: all)")
    parser.add_argument("--seeds", type=int, default=50, help="seeds 0..N-1 per task")
    parser.add_argument("--defect", default="clean",
                        help="clean|jitter|hesitation|sloppy|mode_mix|blind|drop")
    parser.add_argument("--config", default=None, help="defect strengths (config/sim_tasks.yaml)")
    parser.add_argument("--json", default=None, metavar="OUT", help="also write results as JSON")


def run(args: argparse.Namespace) -> int:
    from athena_ros.sim.survey import expert_success
    from athena_ros.sim.tasks import TASKS

    def show(task: str, r: dict, seconds: float) -> None:
        replayed = r.get("labels_replayed", 0)
        print(
            f"{task:16s} {args.defect:10s} {r['success']:3d}/{r['episodes']} = {r['rate']:6.1%}"
            f"  mean {r['mean_steps']:.0f} steps"
            + (f"  labels replayed {r['labels_replayed_success']}/{replayed}" if replayed else "")
            + f"  ({seconds:.1f} s)",
            flush=True,
        )

    try:
        results = expert_success(args.tasks or list(TASKS), args.seeds, args.defect,
                                 args.config, on_task=show)
    except ValueError as err:
        print(f"error: {err}")
        return 2
    mean = sum(r["rate"] for r in results.values()) / len(results)
    print(f"{'mean':16s} {args.defect:10s} {mean:.1%}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"defect": args.defect, "seeds": args.seeds, "tasks": results,
                       "mean_rate": mean}, f, indent=2)
    return 0
