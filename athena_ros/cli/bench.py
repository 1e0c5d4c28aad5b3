"""``athena-ros bench BENCH``: run one benchmark; each writes JSON and its RESULTS.md table.

The benchmarks live in :mod:`athena_ros.bench` and register here in ``BENCHES`` (name ->
(module, help)); a benchmark module exposes ``add_arguments(parser)`` and ``run(args) -> int``
and is imported when the parser is built, like the verbs of :mod:`athena_ros.cli`, so it must
not import torch at module level.
"""

from __future__ import annotations

import argparse
import importlib

BENCHES: dict[str, tuple[str, str]] = {
    "decompose": (
        "athena_ros.bench.decompose",
        "Where the influence scores' noise comes from: draws, rollouts, seeds, checkpoints.",
    ),
    "faults": (
        "athena_ros.bench.faults",
        "Curation under SIGKILLs at random points and concurrent runs: reruns identical?",
    ),
    "featurize": (
        "athena_ros.bench.featurize",
        "Eq. 5 Kronecker featurization vs dense per-sample gradients x projection.",
    ),
    "hessian": (
        "athena_ros.bench.hessian",
        "RTA (Eq. 6) vs the dense damped inverse (Eq. 3): time, memory, selection agreement.",
    ),
    "lds": (
        "athena_ros.bench.lds",
        "Linear datamodeling score of the curvature variants on subset fine-tunes from a base.",
    ),
    "quality": ("athena_ros.bench.quality", "Curated subsets vs full data in sim (Fig. 4, 9)."),
    "scale": (
        "athena_ros.bench.scale",
        "The influence pipeline as 1, 2, ... torchrun ranks: time, speedup, equal results.",
    ),
    "recorder": (
        "athena_ros.bench.recorder",
        "Recorder under ALOHA load: per-topic loss, MB/s, CPU, stop latency, ceilings.",
    ),
    "speed": ("athena_ros.bench.speed", "Table 1: unaccelerated vs ATHENA, time and memory."),
    "store": (
        "athena_ros.bench.store",
        "The feature store's size per on-disk form; the float16 form's change of the ranking.",
    ),
    "vision": (
        "athena_ros.bench.vision",
        "The vision policy (conv encoder): Eq. 5 vs dense featurization, training step time.",
    ),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="bench", metavar="BENCH", required=True)
    for name, (module_name, help_text) in BENCHES.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_bench_module=module_name)
        importlib.import_module(module_name).add_arguments(p)
        if not any(a.dest == "no_progress" for a in p._actions):  # also after the bench's name
            p.add_argument("--no-progress", action="store_true", default=argparse.SUPPRESS,
                           help="no progress bars")


def run(args: argparse.Namespace) -> int:
    return int(importlib.import_module(args._bench_module).run(args) or 0)
