"""``athena-ros curate``: bag-replay curation offline, the same core as the curator node."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
from pathlib import Path

from athena_ros.curation.job import METHODS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--bags", type=Path, required=True,
                        help="dataset directory: one rosbag2 episode directory per episode")
    parser.add_argument("--checkpoint", type=Path,
                        help="policy checkpoint directory (needed by athena, global, cupid and "
                        "demo_score)")
    parser.add_argument("--ratio", type=float, default=0.25,
                        help="filtering ratio rho: fraction of demos REMOVED, in [0, 1)")
    parser.add_argument("--method", choices=METHODS, default="athena",
                        help="athena (MII), global (no MII), cupid (per-task influence), "
                        "demo_score (rollout-state classifier) or an App. B.3 baseline")
    parser.add_argument("--config", type=Path, default=None,
                        help="influence config YAML (default: config/influence.yaml if present)")
    parser.add_argument("--min-rollouts", type=int, default=2,
                        help="refuse influence curation with fewer labeled rollouts")
    parser.add_argument("--mapping", default=None,
                        help="topic mapping for bags recorded by other tools: an installed "
                        "mapping's name (interbotix_aloha) or a YAML file (default: our topics)")
    parser.add_argument("--adapter", default=None, metavar="MODULE:FACTORY",
                        help="your own policy: a plug-in `package.module:factory` or the name "
                        "of an `athena_ros.adapters` entry point; factory(checkpoint, config) "
                        "returns the InfluenceAdapter for --checkpoint (default: our policy)")
    parser.add_argument("--task", default=None,
                        help="task of bags that do not name one in their custom_data")
    parser.add_argument("--exclude-flagged", action="store_true",
                        help="leave out demos the recorder flagged (lost /action messages, "
                             "incomplete recording)")
    parser.add_argument("--out", type=Path, default=None,
                        help="where every output goes: a report directory, or a result JSON "
                        "FILE.json with the plots and the feature cache beside it (default: "
                        "<bags>_report/, i.e. <bags>_report/curation_<method>.json)")
    parser.add_argument("--cache-dir", type=Path, default=None,
                        help="feature cache directory (default: the config's store.root, else "
                        "features/ in the report directory); reused while episodes, checkpoint "
                        "and config are unchanged")
    parser.add_argument("--publish", action="store_true",
                        help="also publish the result on /athena/retained_demos (live graph)")
    parser.add_argument("--launcher", choices=("none", "torchrun"), default="none",
                        help="torchrun: run the influence stages as --nproc ranks "
                        "(torch.distributed; episodes sharded, Hessian sketch all-reduced)")
    parser.add_argument("--nproc", type=int, default=2,
                        help="ranks (processes) with --launcher torchrun")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch threads per process (1: leaves the other core of a "
                        "2-core machine to the robot and recorder)")
    parser.add_argument("--device", default=None,
                        help="cpu | cuda | cuda:N for the featurizer, RTA products and S "
                        "(default: the config's runtime.device)")


def run(args: argparse.Namespace) -> int:
    import torch

    from athena_ros.curation.job import CurationError, curate, feature_cache, write_report
    from athena_ros.curation.job import report_dir as default_report_dir
    from athena_ros.episodes.mapping import load_mapping
    from athena_ros.influence import distributed
    from athena_ros.influence.config import InfluenceConfig

    torch.set_num_threads(max(1, args.threads))
    rank = int(os.environ.get("RANK", "0"))
    tag = f"[rank {rank}] " if distributed.launched() else ""
    logging.basicConfig(level=logging.INFO if rank == 0 else logging.WARNING,
                        format=f"%(levelname)s {tag}%(name)s: %(message)s")
    config_path = args.config or (Path("config/influence.yaml")
                                  if Path("config/influence.yaml").is_file() else None)
    config = InfluenceConfig.from_yaml(config_path) if config_path else InfluenceConfig()
    if args.device:
        config = dataclasses.replace(config, runtime=dataclasses.replace(
            config.runtime, device=args.device))
    as_file = args.out is not None and args.out.suffix == ".json"
    report_dir = (args.out.parent if as_file else args.out) or default_report_dir(args.bags)
    try:
        if args.launcher == "torchrun" and not distributed.launched():
            from athena_ros.curation.launch import curate_args, curate_torchrun

            cache = feature_cache(config, report_dir, args.cache_dir)
            outcome = curate_torchrun(args.nproc, curate_args(
                args.bags, args.method, args.ratio, args.checkpoint, config_path,
                args.min_rollouts, args.mapping, args.task, config.runtime.device,
                args.adapter, getattr(args, "exclude_flagged", False), cache))
        else:
            reducer, _ = distributed.init_distributed(config.runtime.device)
            mapping = load_mapping(args.mapping)
            try:
                outcome = curate(args.bags, args.method, args.ratio, args.checkpoint, config,
                                 args.min_rollouts, mapping, args.task, args.adapter,
                                 exclude_flagged=getattr(args, "exclude_flagged", False),
                                 reducer=reducer, report=report_dir, cache_dir=args.cache_dir)
            finally:
                distributed.finish()
            if reducer.rank != 0:
                return 0  # rank 0 writes the report
    except (CurationError, ValueError) as exc:
        print(f"athena-ros curate: {exc}")
        return 1
    report = write_report(outcome, report_dir)
    out = report["json"]
    if as_file:
        out = args.out
        out.write_text(json.dumps(outcome.to_dict(), indent=2), encoding="utf8")
    for task, counts in outcome.tasks.items():
        print(f"{task}: kept {counts['kept']} of {counts['total']}")
    for reason in outcome.skipped:
        print(f"skipped {reason}")
    for d in (d for d in outcome.demos if d.flagged):
        print(f"flagged {d.episode_id} ({'kept' if d.kept else 'removed'}): {d.flagged} "
              "(--exclude-flagged leaves it out)")
    print(f"result: {out}\nplots: {report['scores_png']}, {report['kept_png']}")
    if args.publish:
        from athena_ros.nodes.publish import publish_result

        publish_result(outcome)
        print("published on /athena/retained_demos")
    return 0
