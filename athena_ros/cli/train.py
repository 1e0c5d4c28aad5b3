"""``athena-ros train``: train the flow-matching policy on the demo bags of a dataset.

Bags from other recording tools are read through ``--mapping`` (``--task`` names their task);
``--obs`` picks what the policy observes (the observation spec stored in the checkpoint).
"""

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
    parser.add_argument("--mapping", default=None,
                        help="topic mapping of bags recorded by other tools: an installed "
                        "mapping's name (interbotix_aloha) or a YAML file; default our topics")
    parser.add_argument("--task", default=None,
                        help="task of bags that do not name one in their custom_data")
    parser.add_argument("--obs", default=None,
                        help="what the policy observes: proprio (joint positions and "
                        "velocities), state (proprio + object pose), images (proprio + the "
                        "mapping's cameras), joined with + (images+state); default state "
                        "where the mapping has an object pose topic, else proprio")
    parser.add_argument("--image-size", default="24x32",
                        help="HxW every camera image is resized to (with --obs images)")
    parser.add_argument("--sync-tolerance-ms", type=float, default=30.0,
                        help="largest age of the camera frame a sample takes (ms)")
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
    parser.add_argument("--keep-checkpoints", type=int, default=None,
                        help="K: also keep the last K checkpoints (one each --checkpoint-every "
                             "steps) under OUT/history, for ensembles (influence.yaml "
                             "ensemble.checkpoints)")
    parser.add_argument("--checkpoint-every", type=int, default=None,
                        help="steps between checkpoints (default 1000)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--resume", action="store_true", help="continue the checkpoint in --out")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _observation_spec(args: argparse.Namespace, mapping):
    """The observation spec of ``--obs`` / ``--image-size`` / ``--sync-tolerance-ms``."""
    import dataclasses

    from athena_ros.episodes.observation import ObservationSpec, default_spec

    has_pose = bool(mapping.object_pose)
    if args.obs is None:
        spec = default_spec(has_pose)
    else:
        try:
            h, w = (int(v) for v in args.image_size.lower().split("x"))
        except ValueError:
            raise ValueError(f"--image-size must be HxW, got {args.image_size!r}") from None
        spec = ObservationSpec.parse(args.obs, mapping.cameras, has_pose, (h, w))
    return dataclasses.replace(spec, tolerance_ms=args.sync_tolerance_ms)


def run(args: argparse.Namespace) -> int:
    from athena_ros.episodes import load_episodes
    from athena_ros.episodes.errors import EpisodeError
    from athena_ros.episodes.facts import KIND_DEMO
    from athena_ros.episodes.ids import read_ids
    from athena_ros.episodes.mapping import load_mapping
    from athena_ros.policy.config import PRESETS, PolicyConfig, TrainConfig
    from athena_ros.policy.data import check_demos
    from athena_ros.policy.train import train_policy

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.preset not in PRESETS:
        print(f"unknown preset {args.preset!r}; known: {sorted(PRESETS)}")
        return 2
    try:
        mapping = load_mapping(args.mapping)
        spec = _observation_spec(args, mapping)
        ids = read_ids(args.episodes) if args.episodes else None
        episodes, bad = load_episodes(args.bags, ids, kind=KIND_DEMO, mapping=mapping,
                                      task=args.task, spec=spec)
    except (ValueError, EpisodeError) as exc:
        print(f"athena-ros train: {exc}")
        return 2
    for info in bad:
        print(f"skipping bad episode: {info.error}")
    if not episodes:
        print(f"no readable demo episodes in {args.bags}")
        return 1
    try:
        check_demos(episodes, spec)
    except ValueError as exc:
        print(exc)
        return 2
    logging.getLogger(__name__).info("observation: %s", spec.describe())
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
    policy_cfg = PolicyConfig(**{**PRESETS[args.preset], **overrides}, observation=spec)
    train = {
        k: v
        for k, v in (
            ("steps", args.steps),
            ("batch_size", args.batch_size),
            ("lr", args.lr),
            ("state_noise", args.state_noise),
            ("ema", args.ema),
            ("keep_checkpoints", args.keep_checkpoints),
            ("checkpoint_every", args.checkpoint_every),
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
