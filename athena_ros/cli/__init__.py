"""`athena-ros`: offline commands over the same core the ROS nodes use.

Each verb lives in its own module of this package (``athena_ros.cli.<verb>``) exposing
``add_arguments(parser)`` and ``run(args) -> int``; the work it asks for lives in the core or
the nodes. A verb module imports that work only when its verb runs, so ``--help`` stays fast.
Like the nodes, this package is an edge: it may import the nodes and the core, and neither
imports it.
"""

from __future__ import annotations

import argparse
import importlib

# verb -> one-line help. The verb's module is athena_ros.cli.<verb, - as _>. Add a verb by
# adding a line here and its module beside this file.
VERBS: dict[str, str] = {
    "bench": "Benchmarks (results as JSON and a markdown table in RESULTS.md).",
    "experts": "success of the scripted sim experts per task",
    "record-sim": "record scripted sim demos as episode bags",
    "pretrain": "build (or find) the cached multitask base of a pretraining recipe",
    "train": "train the flow-matching policy on demo bags",
    "eval": "success per task of a checkpoint in the simulator",
    "curate": "curate a dataset of episode bags offline",
    "label": "label a rollout success or failure (operator)",
    "tag": "write episode facts (task, kind, label) into bags",
    "loop": "one round of the curation loop in simulation",
    "export": "export a curation's kept episodes as bags, a LeRobot dataset or a list",
    "inspect": "streams, facts, sync gaps and fitting mapping of a bag, HDF5 file, dataset or "
               "LeRobot dataset",
    "doctor": "check a live graph's topics: publishers' QoS, rate, latency, loss, and the fix",
    "cache": "the feature store: list its keys (du) or remove keys (prune)",
}


def module_name(verb: str) -> str:
    """The module of ``verb``: ``record-sim`` -> ``athena_ros.cli.record_sim``."""
    return f"{__name__}.{verb.replace('-', '_')}"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="athena-ros",
        description="ATHENA robot data curation: record, train, evaluate, curate, benchmark.",
    )
    sub = parser.add_subparsers(dest="verb", metavar="VERB")
    for verb, help_text in VERBS.items():
        verb_parser = sub.add_parser(verb, help=help_text, description=help_text)
        verb_parser.set_defaults(_module=module_name(verb))
        _module(module_name(verb)).add_arguments(verb_parser)
        if not any(a.dest == "no_progress" for a in verb_parser._actions):
            verb_parser.add_argument("--no-progress", action="store_true",
                                     help="no progress bars")
    return parser


def _module(name: str):
    return importlib.import_module(name)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "verb", None):
        parser.print_help()
        return 2
    from athena_ros import progress

    progress.enable(progress.DEFAULT and not args.no_progress)
    return int(_module(args._module).run(args) or 0)
