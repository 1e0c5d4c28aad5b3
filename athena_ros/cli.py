"""`athena-ros`: offline commands over the same core the ROS nodes use.

Each verb lives in its own module exposing ``add_arguments(parser)`` and ``run(args) -> int``;
modules are imported only when their verb runs, so ``--help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# verb -> (module, one-line help). Add a verb by adding a line here.
VERBS: dict[str, tuple[str, str]] = {
    "bench": ("athena_ros.bench.cli", "Benchmarks (results as JSON and a markdown table in RESULTS.md)."),  # noqa: E501
    "experts": ("athena_ros.sim.cli", "success of the scripted sim experts per task"),
    "record-sim": ("athena_ros.sim.record", "record scripted sim demos as episode bags"),
    "train": ("athena_ros.policy.train_cli", "train the flow-matching policy on demo bags"),
    "eval": ("athena_ros.policy.eval_cli", "success per task of a checkpoint in the simulator"),
    "curate": ("athena_ros.nodes.curate_cli", "curate a dataset of episode bags offline"),
    "label": ("athena_ros.nodes.label_cli", "label a rollout success or failure (operator)"),
    "tag": ("athena_ros.episodes.tag", "write episode facts (task, kind, label) into bags"),
    "loop": ("athena_ros.nodes.loop_cli", "one round of the curation loop in simulation"),
    "export": ("athena_ros.curation.export", "export a curation's kept episodes as bags, a "
               "LeRobot dataset or a list"),
    "inspect": ("athena_ros.episodes.inspect", "streams, facts, sync gaps and fitting mapping "
                "of a bag, HDF5 file, dataset or LeRobot dataset"),
    "doctor": ("athena_ros.nodes.doctor", "check a live graph's topics: publishers' QoS, rate, "
               "latency, loss, and the fix"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="athena-ros",
        description="ATHENA robot data curation: record, train, evaluate, curate, benchmark.",
    )
    sub = parser.add_subparsers(dest="verb", metavar="VERB")
    for verb, (module_name, help_text) in VERBS.items():
        verb_parser = sub.add_parser(verb, help=help_text, description=help_text)
        verb_parser.set_defaults(_module=module_name)
        _module(module_name).add_arguments(verb_parser)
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


if __name__ == "__main__":
    sys.exit(main())
