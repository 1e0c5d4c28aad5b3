"""`athena-ros experts`: success of the scripted experts per task over seeds 0..N-1."""

from __future__ import annotations

import argparse
import json


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--tasks", nargs="+", default=None, help="tasks (default: all)")
    parser.add_argument("--recipe", default=None, metavar="YAML",
                        help="the tasks of a recipe (config/sim_pool_multitask.yaml, "
                        "config/sim_pretrain.yaml), with its strengths and stated rates")
    parser.add_argument("--family", default=None, choices=("lift", "place", "transfer"),
                        help="only the tasks of this family")
    parser.add_argument("--seeds", type=int, default=50, help="seeds 0..N-1 per task")
    parser.add_argument("--defect", default="clean",
                        help="the defect every demo gets: clean, or one of sim/defects.py's "
                        "DEFECTS (jitter, hesitation, sloppy, mode_mix, blind, drop, and the "
                        "local ones pause, jitter_burst, regrasp, idle_ends)")
    parser.add_argument("--config", default=None, help="defect strengths (config/sim_tasks.yaml)")
    parser.add_argument("--json", default=None, metavar="OUT", help="also write results as JSON")


def _tasks_and_rates(args: argparse.Namespace) -> tuple[list[str], dict[str, float], str | None]:
    """The tasks to survey, their stated clean-expert rates (from a recipe) and the config."""
    from athena_ros.sim.tasks import TASKS

    tasks, rates, config = list(args.tasks or TASKS), {}, args.config
    if args.recipe:
        from athena_ros.sim.recipes import load_recipe

        recipe = load_recipe(args.recipe)
        tasks = [t for t in recipe.tasks if not args.tasks or t in args.tasks]
        rates, config = recipe.expert_success, config or recipe.path
    if args.family:
        tasks = [t for t in tasks if t in TASKS and TASKS[t].family == args.family]
    return tasks, rates, config


def run(args: argparse.Namespace) -> int:
    from athena_ros.sim.defects import check_defect
    from athena_ros.sim.survey import expert_success

    try:
        check_defect(args.defect)
        tasks, rates, config = _tasks_and_rates(args)
    except (ValueError, FileNotFoundError) as err:
        print(f"error: {err}")
        return 2

    def show(task: str, r: dict, seconds: float) -> None:
        replayed = r.get("labels_replayed", 0)
        stated = rates.get(task) if args.defect == "clean" else None
        if stated is not None:
            r["stated_rate"], r["meets_stated"] = stated, r["rate"] >= stated
        print(
            f"{task:28s} {args.defect:10s} {r['success']:3d}/{r['episodes']} = {r['rate']:6.1%}"
            f"  mean {r['mean_steps']:.0f} steps"
            + (f"  labels replayed {r['labels_replayed_success']}/{replayed}" if replayed else "")
            + (f"  stated >= {stated:.0%}: {'ok' if r['meets_stated'] else 'BELOW'}"
               if stated is not None else "")
            + f"  ({seconds:.1f} s)",
            flush=True,
        )

    if not tasks:
        print("error: no task selected")
        return 2
    try:
        results = expert_success(tasks, args.seeds, args.defect, config, on_task=show)
    except ValueError as err:
        print(f"error: {err}")
        return 2
    mean = sum(r["rate"] for r in results.values()) / len(results)
    print(f"{'mean':28s} {args.defect:10s} {mean:.1%}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"defect": args.defect, "seeds": args.seeds, "tasks": results,
                       "mean_rate": mean}, f, indent=2)
    return 0
