"""``athena-ros tag``: write episode facts into episodes recorded by other tools
(:mod:`athena_ros.episodes.tag`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from athena_ros.episodes import facts as F
from athena_ros.episodes.tag import LABELS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Write episode facts (athena.* keys of metadata.yaml custom_data) into bags recorded "
        "by other tools, e.g. `ros2 bag record`, or into the JSON sidecar of ALOHA HDF5 "
        "episodes. All paths are checked before any is written."
    )
    parser.add_argument("paths", nargs="+", type=Path, metavar="EPISODE",
                        help="bag directories (with metadata.yaml), episode_N.hdf5 files or "
                        "LeRobot episodes (<dataset root>/episode_NNNNNN; facts go to the "
                        "sidecar <root>.athena.json)")
    parser.add_argument("--task", default=None, help="task name (athena.task)")
    parser.add_argument("--kind", choices=sorted(F.KINDS), default=None,
                        help="demo or rollout (athena.kind; default: keep, else demo)")
    parser.add_argument("--label", choices=LABELS, default=None,
                        help="a rollout's outcome, as an operator label (athena.label)")
    parser.add_argument("--dataset", default=None, help="dataset name (athena.dataset)")


def run(args: argparse.Namespace) -> int:
    from athena_ros.episodes.errors import EpisodeError
    from athena_ros.episodes.tag import tag

    try:
        results = tag(args.paths, args.task, args.kind, args.label, args.dataset)
    except (ValueError, EpisodeError, OSError) as exc:
        print(f"athena-ros tag: {exc}; nothing was written")
        return 1
    for path, custom in zip(args.paths, results, strict=True):
        facts = ", ".join(
            f"{k.removeprefix('athena.')}={custom[k]}"
            for k in (F.KEY_EPISODE_ID, F.KEY_DATASET, F.KEY_KIND, F.KEY_TASK, F.KEY_LABEL)
            if k in custom
        )
        print(f"tagged {path}: {facts}")
    return 0
