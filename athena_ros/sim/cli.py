"""`athena-ros experts`: success of the scripted experts per task over seeds 0..N-1."""

from __future__ import annotations

import argparse
import json
import time


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--tasks", nargs="+", default=None, help="tasks (default: all)")
    parser.add_argument("--seeds", type=int, default=50, help="seeds 0..N-1 per task")
    parser.add_argument("--defect", default="clean",
                        help="clean|jitter|hesitation|sloppy|mode_mix|blind|drop")
    parser.add_argument("--config", default=None, help="defect strengths (config/sim_tasks.yaml)")
    parser.add_argument("--json", default=None, metavar="OUT", help="also write results as JSON")


def run(args: argparse.Namespace) -> int:
    from athena_ros.sim.dataset import load_defect_params, run_expert
    from athena_ros.sim.defects import check_defect
    from athena_ros.sim.env import AlohaSim
    from athena_ros.sim.tasks import TASKS

    tasks = args.tasks or list(TASKS)
    try:
        check_defect(args.defect)
        unknown = [t for t in tasks if t not in TASKS]
        if unknown:
            raise ValueError(f"unknown task(s) {unknown}; known: {sorted(TASKS)}")
        if args.seeds < 1:
            raise ValueError("--seeds must be at least 1")
    except ValueError as err:
        print(f"error: {err}")
        return 2
    sim = AlohaSim()
    results = {}
    for task in tasks:
        params = load_defect_params(args.config, task)[args.defect]
        start = time.perf_counter()
        episodes = [run_expert(task, s, args.defect, sim, params) for s in range(args.seeds)]
        ok = sum(e.success for e in episodes)
        relabelled = [e for e in episodes if e.executed is not None]
        replay_ok = sum(_replay_labels(sim, e) for e in relabelled)
        results[task] = {
            "success": ok,
            "episodes": len(episodes),
            "rate": ok / len(episodes),
            "mean_steps": sum(len(e) for e in episodes) / len(episodes),
            "failed_seeds": [e.seed for e in episodes if not e.success],
        }
        if relabelled:  # labels differ from what the robot executed: would they work?
            results[task]["labels_replayed_success"] = replay_ok
        print(
            f"{task:16s} {args.defect:10s} {ok:3d}/{len(episodes)} = {ok / len(episodes):6.1%}"
            f"  mean {results[task]['mean_steps']:.0f} steps"
            + (f"  labels replayed {replay_ok}/{len(relabelled)}" if relabelled else "")
            + f"  ({time.perf_counter() - start:.1f} s)",
            flush=True,
        )
    mean = sum(r["rate"] for r in results.values()) / len(results)
    print(f"{'mean':16s} {args.defect:10s} {mean:.1%}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"defect": args.defect, "seeds": args.seeds, "tasks": results,
                       "mean_rate": mean}, f, indent=2)
    return 0


def _replay_labels(sim, episode) -> bool:
    """Success of executing an episode's recorded labels open loop from its reset."""
    sim.reset(episode.task, episode.seed)
    for action in episode.actions:
        sim.step(action)
    return bool(sim.success())
