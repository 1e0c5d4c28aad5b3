"""``athena-ros loop`` (``make demo``): one round of the curation loop in simulation.

Its defaults are the quality study's (RESULTS.md, "Pre-registered ratios"): the method with the
best ranking on the development seeds at its pre-registered ratio (config/quality_rho.yaml),
and ``bench quality``'s curation rollouts. The demos follow the default mix
(config/sim_tasks.yaml): on the study's harmful pool a policy of the demo's size wins none of
its rollouts (0/80, RESULTS.md), and leaves curation no success to learn from. Both policies
are fine-tuned from the pretrained base (``--init base``, config/pretrain.yaml; built first
when it is not cached, which the loop says with its cost), ``--init scratch`` trains them from
scratch with the study's 6000-step budget.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from athena_ros.curation import methods

#: Training budgets: fine-tuning from the base, and from scratch (the quality study's).
FROM_BASE_STEPS, SCRATCH_STEPS = 2000, 6000


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--bags", type=Path, default=Path("bags"), help="bag root")
    parser.add_argument("--dataset", default="sim_demo", help="dataset name under the bag root")
    parser.add_argument("--tasks", nargs="+", default=["lift_right", "lift_left"])
    parser.add_argument("--demos", type=int, default=50, help="demos per task (scripted teleop)")
    parser.add_argument("--mix", default=None,
                        help="defect mix YAML of the demos (default config/sim_tasks.yaml; the "
                        "quality study's pool: config/sim_tasks_harmful.yaml)")
    parser.add_argument("--rollouts", type=int, default=20,
                        help="rollouts per task and round (the same seeds in both rounds)")
    parser.add_argument("--method", default=methods.DEFAULT_METHOD, choices=methods.names(),
                        help="curation method (default: the one every door uses, the "
                        "pre-registered evaluation's best curation)")
    parser.add_argument("--ratio", type=float, default=None,
                        help="fraction of demos removed (default: the method's ratio in "
                        "--rho-file)")
    parser.add_argument("--rho-file", default=None,
                        help="pre-registered ratios per method (default config/quality_rho.yaml)")
    parser.add_argument("--preset", default="small",
                        help="policy size from scratch: tiny, small, large")
    parser.add_argument("--init", default="base",
                        help="where both policies start: base (the pretrained base of "
                        "config/pretrain.yaml, built first when not cached), a recipe YAML, a "
                        "checkpoint directory, or scratch")
    parser.add_argument("--cache-dir", type=Path, default=None,
                        help="where bases are cached (default ~/.cache/athena_ros/bases)")
    parser.add_argument("--train-steps", type=int, default=None,
                        help=f"steps of the initial policy (default {FROM_BASE_STEPS} from a "
                        f"base, {SCRATCH_STEPS} from scratch)")
    parser.add_argument("--finetune-steps", type=int, default=None,
                        help="steps of the curated policy, from the same start: the same "
                        "budget by default")
    parser.add_argument("--batch-size", type=int, default=128,
                        help="batch of the initial training and the fine-tuning (smaller "
                        "keeps a vision round short)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep",
                        help="realtime: the simulated robot free-runs at 50 Hz on the wall clock "
                        "(latest action held) and policy_runner sends chunked actions per tick")
    parser.add_argument("--obs", default="state",
                        help="what the policy observes: state (joints + object pose), proprio, "
                        "or images (joints + the simulator's three cameras, rendered by "
                        "sim_robot, recorded, and read by a conv encoder)")
    parser.add_argument("--image-size", default="24x32",
                        help="HxW of the vision policy's images (with --obs images)")
    parser.add_argument("--adapter", default="",
                        help="run, curate with and train a plug-in policy instead of ours "
                        "(package.module:factory or an athena_ros.adapters entry point; its "
                        "act drives the robot); needs --trainer")
    parser.add_argument("--trainer", default="",
                        help="the plug-in policy's training: a command with {retained} / "
                        "{out} / {dataset}, or package.module:function(retained, out) "
                        "(athena_ros.policy.external); the initial and the curated policy")
    parser.add_argument("--fresh", action="store_true",
                        help="delete the dataset first (the demo always starts fresh)")


def run(args: argparse.Namespace) -> int:
    import shutil

    from athena_ros.curation.methods.registry import ratio_of
    from athena_ros.nodes.loop import LoopConfig, run_loop

    dataset = args.bags / args.dataset
    if args.fresh:
        shutil.rmtree(dataset, ignore_errors=True)
        shutil.rmtree(args.bags / f"{args.dataset}_report", ignore_errors=True)
        shutil.rmtree(args.bags / "checkpoints", ignore_errors=True)
    elif dataset.exists() and any(dataset.iterdir()):
        print(f"{dataset} already holds episodes; pass --fresh to start over")
        return 1
    steps = args.train_steps or (SCRATCH_STEPS if args.init == "scratch" else FROM_BASE_STEPS)
    cfg = LoopConfig(
        bag_root=args.bags, dataset=args.dataset, tasks=tuple(args.tasks),
        demos_per_task=args.demos, rollouts_per_task=args.rollouts, method=args.method,
        ratio=(args.ratio if args.ratio is not None
               else ratio_of(args.method, args.rho_file)),
        mix=args.mix, preset=args.preset, init=args.init, cache_dir=args.cache_dir,
        train_steps=steps, finetune_steps=args.finetune_steps or steps,
        batch_size=args.batch_size, seed=args.seed,
        clock=args.clock,
        log_dir=Path("build/loop_logs"), obs=args.obs,
        image_size=tuple(int(v) for v in args.image_size.lower().split("x")),
        adapter=args.adapter, trainer=args.trainer,
    )
    if args.adapter and not args.trainer:
        print("athena-ros loop: --adapter needs --trainer (the plug-in policy's training)")
        return 1
    try:
        run_loop(cfg)
    except KeyboardInterrupt as exc:  # SIGINT, SIGTERM or SIGHUP: every node was stopped
        print(f"athena-ros loop: interrupted ({exc or 'SIGINT'}); every node it started is "
              "stopped; logs in build/loop_logs")
        return 130
    return 0
