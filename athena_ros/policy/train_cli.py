"""``athena-ros train``: train the flow-matching policy on the demo bags of a dataset."""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--bags", type=Path, required=True, help="dataset directory of demo bags")
    parser.add_argument(
        "--episodes",
        type=Path,
        default=None,
        help="file of episode ids to train on, one a line ('#' comments); default all demos",
    )
    parser.add_argument("--out", type=Path, required=True, help="checkpoint directory")
    parser.add_argument("--preset", default="small", help="policy size: tiny | small | large")
    parser.add_argument("--steps", type=int, default=None, help="optimizer steps")
    parser.add_argument("--batch-size", type=int, default=None)
    parser.add_argument("--lr", type=float, default=None)
    parser.add_argument(
        "--state-noise", type=float, default=None, help="std (rad) of arm-state noise"
    )
    parser.add_argument("--ema", type=float, default=None,
                        help="decay of the weights' moving average used for rollouts (0: off)")
    parser.add_argument("--horizon", type=int, default=None, help="action chunk length H")
    parser.add_argument("--execute", type=int, default=None, help="actions executed per chunk")
    parser.add_argument("--hidden", type=int, default=None, help="override the preset's width")
    parser.add_argument("--blocks", type=int, default=None, help="override the preset's depth")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2, help="torch threads")
    parser.add_argument("--resume", action="store_true", help="continue the checkpoint in --out")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def read_ids(path: Path) -> list[str]:
    """Episode ids from a file: one a line, blank lines and '#' comments ignored."""
    lines = (line.split("#", 1)[0].strip() for line in path.read_text().splitlines())
    return [line for line in lines if line]


def run(args: argparse.Namespace) -> int:
    from athena_ros.episodes import load_episodes
    from athena_ros.episodes.facts import KIND_DEMO
    from athena_ros.policy.config import PRESETS, PolicyConfig, TrainConfig
    from athena_ros.policy.train import train_policy

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.preset not in PRESETS:
        print(f"unknown preset {args.preset!r}; known: {sorted(PRESETS)}")
        return 2
    ids = read_ids(args.episodes) if args.episodes else None
    episodes, bad = load_episodes(args.bags, ids, kind=KIND_DEMO)
    for info in bad:
        print(f"skipping bad episode: {info.error}")
    if not episodes:
        print(f"no readable demo episodes in {args.bags}")
        return 1
    overrides = {
        k: v
        for k, v in (
            ("horizon", args.horizon),
            ("execute", args.execute),
            ("hidden", args.hidden),
            ("blocks", args.blocks),
        )
        if v is not None
    }
    policy_cfg = PolicyConfig(**{**PRESETS[args.preset], **overrides})
    train = {
        k: v
        for k, v in (
            ("steps", args.steps),
            ("batch_size", args.batch_size),
            ("lr", args.lr),
            ("state_noise", args.state_noise),
            ("ema", args.ema),
        )
        if v is not None
    }
    train_cfg = TrainConfig(seed=args.seed, threads=args.threads, **train)
    train_policy(
        episodes, args.out, policy_cfg, train_cfg, resume=args.resume, progress=not args.no_progress
    )
    config = json.loads((args.out / "config.json").read_text())
    print(
        json.dumps(
            {
                k: config[k]
                for k in (
                    "step",
                    "loss_ema",
                    "train_seconds",
                    "train_cpu_seconds",
                    "num_samples",
                    "num_parameters",
                )
            }
            | {"checkpoint": str(args.out), "episodes": len(episodes), "bad_episodes": len(bad)},
            indent=2,
        )
    )
    return 0
