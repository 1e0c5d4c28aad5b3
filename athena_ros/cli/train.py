"""``athena-ros train``: train the flow-matching policy on the demo bags of a dataset.

Bags from other recording tools are read through ``--mapping`` (``--task`` names their task);
``--obs`` picks what the policy observes (the observation spec stored in the checkpoint).
``--init`` picks where training starts: from scratch, or fine-tuning from a pretrained base
(``athena-ros pretrain``) or any checkpoint, with exactly its weights. The flags are the fields
of :class:`athena_ros.policy.request.TrainRequest`, the request the finetuner and ``loop`` fill.
``--curation RESULT.json`` trains on what a curation keeps: its kept demos, and for a segment or
weights result their kept stretches and frame weights (:mod:`athena_ros.curation.trim`).
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from athena_ros.policy import request

    parser.add_argument("--bags", type=Path, required=True, help="dataset directory of demo bags")
    parser.add_argument(
        "--episodes",
        type=Path,
        default=None,
        help="file of episode ids to train on, one a line ('#' comments); default all demos",
    )
    parser.add_argument("--out", type=Path, required=True, help="checkpoint directory")
    request.add_arguments(parser)
    parser.add_argument("--cache-dir", type=Path, default=None,
                        help="where pretrained bases are cached (athena-ros pretrain)")
    parser.add_argument("--sync-tolerance-ms", type=float, default=30.0,
                        help="largest age of the camera frame a sample takes (ms)")
    parser.add_argument("--resume", action="store_true", help="continue the checkpoint in --out")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _load_demos(bags: Path, ids_file: Path | None, req, spec, mapping,
                selection=None) -> tuple[list, list]:
    """The demo episodes of ``bags`` (``ids_file`` or a curation's ``selection`` limits them)
    read with ``spec``."""
    from athena_ros.episodes import load_episodes
    from athena_ros.episodes.facts import KIND_DEMO
    from athena_ros.episodes.ids import read_ids

    ids = read_ids(ids_file) if ids_file else None
    if selection is not None:
        if ids is not None:
            raise ValueError("give --episodes or --curation, not both")
        if not selection.demos:
            raise ValueError(f"{req.curation}: the curation keeps no demo to train on")
        ids = selection.demos
    return load_episodes(bags, ids, kind=KIND_DEMO, mapping=mapping, task=req.task, spec=spec)


def _mapping(bags: Path, req, result: dict | None):
    """The mapping to read with: with ``--curation``, the one that read the demos for it
    (another ``--mapping`` is refused); else ``--mapping`` or the dataset's own."""
    from athena_ros.episodes.source import SourceReading, mapping_for_reading, resolve_mapping

    if result is None:
        return resolve_mapping(bags, req.mapping)[0]
    return mapping_for_reading(SourceReading.from_dict(result.get("source_reading")),
                               req.mapping, f"curation {req.curation}")


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from athena_ros.curation import trim
    from athena_ros.episodes.errors import EpisodeError
    from athena_ros.policy.base import BaseError, resolve_init
    from athena_ros.policy.checkpoint import CheckpointError
    from athena_ros.policy.data import check_demos
    from athena_ros.policy.ensemble import train_members
    from athena_ros.policy.request import WARM_START, TrainRequest

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        req = TrainRequest.from_namespace(args)
        if req.init == WARM_START:
            raise ValueError("--init warm_start is the finetuner's; here use --resume, or "
                             "--init CHECKPOINT to fine-tune from a checkpoint's weights")
        result = trim.read_result(req.curation) if req.curation else None
        mapping = _mapping(args.bags, req, result)  # a LeRobot dataset's own by default
        init = resolve_init(req.init, args.cache_dir, progress=not args.no_progress)
        spec = dataclasses.replace(req.spec(mapping, init), tolerance_ms=args.sync_tolerance_ms)
        selection = (trim.selection(result, req.chunk_length(spec, init))
                     if result is not None else None)
        episodes, bad = _load_demos(args.bags, args.episodes, req, spec, mapping, selection)
        kept = trim.kept_frames(selection, episodes) if selection is not None else {}
    except (ValueError, EpisodeError, BaseError, CheckpointError) as exc:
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
    curation = ({"result": str(req.curation), **trim.summary(selection, kept)}
                if selection is not None else None)
    try:
        members = train_members(episodes, args.out, req.policy_config(spec), req.train_config(),
                                req.members, init=init, resume=args.resume,
                                progress=not args.no_progress,
                                meta={"curation": curation} if curation else None, kept=kept)
    except (ValueError, CheckpointError) as exc:
        print(f"athena-ros train: {exc}")
        return 2
    config = json.loads((args.out / "config.json").read_text())
    keys = ("step", "loss_ema", "train_seconds", "train_cpu_seconds", "num_samples",
            "num_parameters", "lineage")
    print(json.dumps({k: config[k] for k in keys}
                     | {"checkpoint": str(args.out), "episodes": len(episodes),
                        "bad_episodes": len(bad)}
                     | ({"curation": curation} if curation else {})
                     | ({"members": [str(p) for p in members]} if len(members) > 1 else {}),
                     indent=2))
    return 0
