"""``athena-ros bench quality``: curated subsets against full data in simulation (Sec. 5, Fig. 4).

Per seed: record the defect mix (full and quick mode: ``config/sim_tasks_harmful.yaml``, 100
demos per task, 35% harmful; ``--mix`` another) or copy the demos of ``--dataset``, train the
full-data multi-task policy (from scratch; ``--init base`` fine-tunes it from the pretrained
base), run labeled rollouts of it (the simulator's success check),
curate with every method of ``curation.job`` (ATHENA = MII, Global = Eq. 2 without MII,
CUPID-style per-task influence, Demo-SCORE, the offline scorers and the App. B.3 baselines) at
each filtering ratio rho (fraction removed), then

* the signal study (``bench.signal``): each ranking's ROC-AUC for the harmful demos, also with
  episode length controlled, and its precision and Youden's J at each rho -- no retraining;
  ``--quick`` stops here, on one development seed; ``--preregister FILE`` writes each
  method's rho from it (``bench.preregister``);
* retrain every subset with the same budget (steps, batch, seed) -- in full mode each method
  at its pre-registered rho (``--rho-file``) -- evaluate it on the same evaluation episodes,
  and report success per method and rho (mean over seeds, pooled 95% Wilson interval, seed
  t-interval, paired difference to ATHENA), demos kept per task (Fig. 9) and the removal
  precision / recall per defect.

Everything lands in a work directory and a stage is skipped when its output exists, so an
interrupted run resumes where it stopped (``bench.quality_jobs``).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import os
import time
from pathlib import Path
from typing import Any

from athena_ros.curation import methods as registry

from . import ablate, common, preregister, sections
from .quality_curations import reselect
from .quality_defs import (
    DEFECT_ORDER,
    DEV_SEEDS,
    HARMFUL,
    HEADING,
    METHODS,
)
from .quality_jobs import run_jobs
from .quality_report import markdown, plots
from .quality_stats import aggregate, removal_stats

__all__ = ["HEADING", "METHODS", "add_arguments", "aggregate", "markdown", "removal_stats",
           "reselect", "run", "settings"]

#: The benchmark's tasks: transfer_cube is left out (7/50 even for a clean-data policy at this
#: budget, RESULTS.md), three tasks keep MII's cross-task structure.
_TASKS = ["lift_right", "lift_left", "place_on_target"]

#: The pool where curation matters: 100 demos per task, 35% harmful in three kinds (jitter,
#: blind, drop; config/sim_tasks_harmful.yaml, each kind harmful by leave-one-out, RESULTS.md).
_POOL = {"tasks": _TASKS, "demos": 100, "mix": "config/sim_tasks_harmful.yaml",
         "harmful": ["jitter", "blind", "drop"]}
#: Every method of a target, retrained in full mode at its pre-registered rho.
_TARGET_METHODS = [m for m in METHODS if m == "random" or registry.get(m).family != "baseline"]
EVAL_SEEDS = [0, 1, 2, 3, 4, 5]

#: Mode -> settings; the CLI flags override the mode's values.
MODES: dict[str, dict[str, Any]] = {
    # full: evaluation seeds 0-5, each method retrained at its rho pre-registered on the
    # development seeds (config/quality_rho.yaml, written by a --preregister run)
    "full": {**_POOL, "rollouts": 20, "eval_episodes": 50, "seeds": EVAL_SEEDS, "rhos": [0.5],
             "preset": "small", "steps": 6000, "batch_size": 128, "state_noise": None,
             "ema": None, "retrain": True, "secondary_methods": None,
             "retrain_methods": _TARGET_METHODS, "rho_file": "config/quality_rho.yaml"},
    # quick: the signal study only, one development seed, the full mode's preparation, at the
    # ratios a pre-registration chooses from
    "quick": {**_POOL, "rollouts": 20, "eval_episodes": 50, "seeds": [DEV_SEEDS[0]],
              "rhos": [0.1, 0.2, 0.3, 0.4, 0.5], "preset": "small", "steps": 6000,
              "batch_size": 128, "state_noise": None, "ema": None, "retrain": False,
              "secondary_methods": None, "retrain_methods": None},
    "tiny": {"tasks": ["lift_right", "lift_left"], "demos": 4, "rollouts": 2, "eval_episodes": 2,
             "seeds": [0], "rhos": [0.5], "preset": "tiny", "steps": 30, "batch_size": 32,
             "state_noise": None, "ema": None, "retrain": True, "secondary_methods": None,
             "retrain_methods": None},
}
# Every policy trains from scratch unless --init: on this pool, fine-tuning from the shipped base
# cost ATHENA its signal (harmful AUC 0.71 -> 0.52, blind 0.80 -> 0.44 over the development
# seeds), so the pre-registered start-point rule kept scratch (RESULTS.md, "The paper's regime:
# `bench quality` fine-tuned from the base").
for _mode_settings in MODES.values():
    _mode_settings.setdefault("init", "scratch")
_FLAGS = ("tasks", "demos", "rollouts", "eval_episodes", "seeds", "rhos", "preset", "steps",
          "batch_size", "state_noise", "ema", "secondary_methods", "retrain_methods", "init")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    common.add_common_arguments(parser, "quality")
    parser.add_argument("--tiny", action="store_true",
                        help="Smoke-test configuration (2 tasks, 4 demos each, one rho).")
    parser.add_argument("--work", default=None,
                        help="Work directory (datasets, checkpoints, evaluations; resumable). "
                             "Default build/bench/quality[_quick|_tiny].")
    parser.add_argument("--tasks", nargs="+", default=None, help="Tasks (>= 3 for MII).")
    parser.add_argument("--demos", type=int, default=None, help="Demos per task.")
    parser.add_argument("--rollouts", type=int, default=None,
                        help="Labeled rollouts per task of the full-data policy, for curation.")
    parser.add_argument("--eval-episodes", type=int, default=None,
                        help="Evaluation episodes per task of every trained policy.")
    parser.add_argument("--seeds", type=int, nargs="+", default=None,
                        help="Seeds: dataset, training and Random baseline seed of a repetition "
                             f"(evaluation 0-5; choose settings on development seeds such as "
                             f"{', '.join(map(str, DEV_SEEDS))}).")
    parser.add_argument("--rhos", type=float, nargs="+", default=None,
                        help="Filtering ratios (fraction of demos removed).")
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    parser.add_argument("--preset", default=None, help="Policy preset: tiny | small | large.")
    parser.add_argument("--steps", type=int, default=None,
                        help="Training steps of every policy (the same budget for all).")
    parser.add_argument("--batch-size", type=int, default=None, help="Training batch size.")
    parser.add_argument("--init", default=None,
                        help="Where every policy starts (TrainRequest.init): scratch (the "
                             "default, chosen on the development seeds), base (the pretrained "
                             "base of config/pretrain.yaml, built first when not cached), a "
                             "recipe YAML or a checkpoint; --steps counts the steps from that "
                             "start.")
    parser.add_argument("--state-noise", type=float, default=None,
                        help="Training arm-state noise (rad); default TrainConfig's.")
    parser.add_argument("--ema", type=float, default=None,
                        help="Decay of the weights' moving average used for rollouts and "
                             "influence (0: off); default TrainConfig's.")
    parser.add_argument("--secondary-methods", nargs="+", default=None, choices=METHODS,
                        help="Methods retrained at the ratios before the last of --rhos (every "
                             "method is curated, and retrained at the last ratio); default: "
                             "the mode's (full: athena random).")
    parser.add_argument("--retrain-methods", nargs="+", default=None, choices=METHODS,
                        help="Only these methods' subsets are retrained and evaluated (every "
                             "method of --methods is still curated and in the signal study); "
                             "default: all of --methods.")
    parser.add_argument("--mix", default=None,
                        help="Defect mix YAML (default config/sim_tasks.yaml).")
    parser.add_argument("--dataset", default=None,
                        help="Run the protocol on the demos of this dataset directory (recorded "
                             "elsewhere) instead of recording the defect mix; needs --truth. "
                             "Its tables go to --out and a report beside it (OUT.md), never "
                             "into --results.")
    parser.add_argument("--truth", default=None,
                        help="JSON map episode_id -> defect name of every demo of --dataset; "
                             "any names (say which are harmful with --harmful).")
    parser.add_argument("--harmful", nargs="+", default=None, metavar="NAME",
                        help="Defect names counted as harmful by the signal study and the "
                             f"removal tables (default: {', '.join(HARMFUL)}); each must occur "
                             "in --truth, or be a simulator defect "
                             f"({', '.join(DEFECT_ORDER[1:])}) without --dataset.")
    parser.add_argument("--preregister", default=None, metavar="FILE",
                        help="Write each method's rho, chosen on these seeds' signal study "
                             "(bench.preregister), to FILE (YAML); refused on evaluation seeds.")
    parser.add_argument("--rho-file", default=None, metavar="FILE",
                        help="Retrain each method at its pre-registered rho from FILE (a "
                             "--preregister output; full mode on the simulator's pool: "
                             "config/quality_rho.yaml); a method the file does not name is "
                             "curated but not retrained.")
    parser.add_argument("--signal-only", action="store_true",
                        help="Stop after the signal study: no retraining (as --quick).")
    parser.add_argument("--ablations", nargs="*", default=None, choices=list(ablate.VARIANTS),
                        help="Also score ATHENA (and the screened ranking, when --methods "
                             "names athena_outlier) under these influence options (bench.ablate;"
                             " none named: all) on the prepared seeds: the signal study's "
                             "ablation table.")
    parser.add_argument("--influence", default="config/influence.yaml",
                        help="Influence engine config (projection, draws, RTA, MII, options).")
    parser.add_argument("--jobs", type=int, default=2,
                        help="Worker processes (one torch thread each); <= the free cores.")
    parser.add_argument("--report-only", action="store_true",
                        help="Only aggregate what the work directory holds (a running or "
                             "interrupted run); no training or evaluation.")


def _mode(args: argparse.Namespace) -> str:
    return "tiny" if args.tiny else "quick" if args.quick else "full"


def settings(args: argparse.Namespace) -> dict[str, Any]:
    """The effective configuration: the mode's defaults, updated by explicit flags."""
    from athena_ros.policy.config import TrainConfig
    from athena_ros.sim.dataset import default_config_path

    mode = _mode(args)
    s = dict(MODES[mode])
    s.update({k: getattr(args, k) for k in _FLAGS if getattr(args, k, None) is not None})
    for key in ("steps", "batch_size", "state_noise", "ema"):
        if s[key] is None:
            s[key] = getattr(TrainConfig(), key)
    if getattr(args, "signal_only", False):
        s["retrain"] = False
    mode_rho_file, mode_mix, mode_harmful = (s.pop(k, None) for k in ("rho_file", "mix",
                                                                        "harmful"))
    # the shipped ratios were chosen on the simulator's pool, not on a user's dataset
    rho_file = getattr(args, "rho_file", None) or (
        None if getattr(args, "dataset", None) else mode_rho_file)
    if rho_file:
        s["method_rho"] = {m: r for m, r in preregister.load(rho_file).items()
                           if m in args.methods}
        s["rho_file"] = str(rho_file)
        s["rhos"] = sorted(set(s["rhos"]) | set(s["method_rho"].values()))
    s.update(mode=mode, methods=list(args.methods), jobs=args.jobs,
             mix=os.path.relpath(args.mix or mode_mix or default_config_path()),
             influence=str(args.influence),
             work=str(args.work or f"build/bench/quality{'' if mode == 'full' else '_' + mode}"),
             dataset=getattr(args, "dataset", None), truth=getattr(args, "truth", None))
    # a user's dataset names its own defects: the mode's harmful names are the simulator's
    s["harmful"] = list(getattr(args, "harmful", None)
                        or (None if s["dataset"] else mode_harmful) or HARMFUL)
    if s["dataset"] or s["truth"]:
        s.update(external_dataset(s["dataset"], s["truth"], s["harmful"]))
    elif off := sorted(set(s["harmful"]) - set(DEFECT_ORDER[1:])):
        raise SystemExit(f"bench quality: --harmful {' '.join(off)}: not simulator defects "
                         f"({', '.join(DEFECT_ORDER[1:])})")
    # the content, not only the path: an edited config must not reuse stale curations
    if not Path(s["influence"]).is_file():
        raise SystemExit(f"bench quality: influence config {s['influence']} not found")
    s["influence_sha"] = hashlib.sha256(Path(s["influence"]).read_bytes()).hexdigest()[:16]
    return s


def external_dataset(dataset: str | None, truth: str | None,
                     harmful: list[str] | tuple[str, ...] = HARMFUL) -> dict[str, Any]:
    """Check ``--dataset`` / ``--truth`` / ``--harmful``; the tasks and demo count they imply.

    The map may use any defect names. Refused with a message naming the problem: a missing
    flag, an unreadable or non-object map, ids that are not demos of the dataset, demos missing
    from the map, a ``harmful`` name the map does not contain, or tasks the simulator cannot
    run."""
    from collections import Counter

    from athena_ros.episodes import load_episodes
    from athena_ros.episodes.facts import KIND_DEMO
    from athena_ros.sim import TASKS

    if not dataset or not truth:
        raise SystemExit("bench quality: --dataset and --truth go together (the demos and "
                         "their ground truth)")
    try:
        mapping = json.loads(Path(truth).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise SystemExit(f"bench quality: cannot read the truth map {truth}: {exc}") from None
    if not isinstance(mapping, dict) or not all(
            isinstance(k, str) and isinstance(v, str) for k, v in mapping.items()):
        raise SystemExit(f"bench quality: {truth} must be a JSON object episode_id -> defect "
                         "name")
    demos, bad = load_episodes(dataset, kind=KIND_DEMO)
    if not demos:
        raise SystemExit(f"bench quality: {dataset} holds no readable demos ({len(bad)} "
                         "unreadable)")
    ids = {d.episode_id for d in demos}
    if unknown := sorted(set(mapping) - ids):
        raise SystemExit(f"bench quality: {truth} names {len(unknown)} ids that are not demos of "
                         f"{dataset}: {unknown[:5]}")
    if missing := sorted(ids - set(mapping)):
        raise SystemExit(f"bench quality: {len(missing)} demos of {dataset} are missing from "
                         f"{truth}: {missing[:5]}")
    names = sorted(set(mapping.values()))
    if absent := [h for h in harmful if h not in names]:
        raise SystemExit(f"bench quality: --harmful {' '.join(absent)}: not a defect name of "
                         f"{truth} (it has {', '.join(names)}); name the harmful ones with "
                         "--harmful NAME...")
    if set(names) <= set(harmful):
        raise SystemExit(f"bench quality: {truth} marks every demo harmful "
                         f"({', '.join(harmful)}): there is nothing to compare them with")
    counts = Counter(d.task for d in demos)
    if off := sorted(set(counts) - set(TASKS)):
        raise SystemExit(f"bench quality: tasks {off} of {dataset} are not simulator tasks "
                         f"({', '.join(sorted(TASKS))}); the protocol runs rollouts in simulation")
    return {"tasks": sorted(counts), "demos": max(counts.values()),
            "dataset": os.path.abspath(dataset), "truth": os.path.abspath(truth)}


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: "
                        "%(message)s", datefmt="%H:%M:%S")
    s = settings(args)
    if args.out == "build/bench/quality.json" and s["dataset"]:
        args.out = "build/bench/quality_dataset.json"  # never a mode's JSON (RESULTS.md's)
    elif args.out == "build/bench/quality.json" and s["mode"] != "full":
        args.out = f"build/bench/quality_{s['mode']}.json"
    work = Path(s["work"])
    work.mkdir(parents=True, exist_ok=True)
    check_work(work, s)
    (work / "settings.json").write_text(json.dumps(s, indent=1) + "\n")
    t0 = time.monotonic()
    failures = 0 if args.report_only else run_jobs(s)
    payload = {**common.header(common.command_line()), "settings": s,
               "wall_seconds": time.monotonic() - t0, "failed_jobs": failures,
               **aggregate(work, s)}
    abl_path = work / "ablations.json"
    if args.ablations is not None and not args.report_only:
        ablate.record(abl_path, ablate.run(work, s, args.ablations or None,
                                           ablate.methods_of(s)))
    if abl_path.exists():
        payload["ablations"] = json.loads(abl_path.read_text())
    if args.preregister:
        write_preregistration(args.preregister, s, payload)
    payload["plots"] = plots(payload, Path(args.out).with_suffix(""))
    common.write_json(args.out, payload)
    if s["dataset"]:  # the user's data: its own report beside --out, never RESULTS.md
        report = Path(args.out).with_suffix(".md")
        report.write_text(f"# {HEADING}: {s['dataset']}\n\n{markdown(payload).strip()}\n")
        logging.getLogger(__name__).info("wrote %s (%s untouched)", report, args.results)
    elif args.results:
        sections.update_mode_sections(
            args.results, HEADING, args.out,
            {"full": "build/bench/quality.json", "quick": "build/bench/quality_quick.json"},
            markdown, payload)
    return 1 if failures else 0


def write_preregistration(path: str, s: dict[str, Any], payload: dict[str, Any]) -> None:
    """Each method's rho from this run's signal study (development seeds only)."""
    if on_eval := sorted(x for x in s["seeds"] if x < 100):  # as bench decompose
        raise SystemExit(f"bench quality: --preregister on evaluation seeds {on_eval} (0-99 "
                         f"are kept for evaluation): choose on development seeds "
                         f"({', '.join(map(str, DEV_SEEDS))})")
    chosen = preregister.choose(payload["signal"]["per_seed"], s["rhos"], s["methods"])
    preregister.write(path, chosen, s["seeds"], common.command_line())
    logging.getLogger(__name__).info("pre-registered %s in %s", ", ".join(
        f"{m} {c['rho']:g}" for m, c in chosen.items()), path)


#: Settings that shape the stored datasets, checkpoints and evaluations of a work directory.
_STORED = ("tasks", "demos", "rollouts", "eval_episodes", "preset", "steps", "batch_size",
           "state_noise", "ema", "mix", "influence", "influence_sha", "dataset", "truth", "init")


def check_work(work: Path, s: dict[str, Any]) -> None:
    """Refuse to resume a work directory made with other settings (seeds, rhos, methods and
    retraining may change: their outputs are separate)."""
    path = work / "settings.json"
    if not path.exists():
        return
    old = json.loads(path.read_text())

    def norm(key: str, value: Any) -> Any:
        if key in ("mix", "influence", "dataset", "truth") and value:
            return os.path.realpath(value)
        return value

    defaults = {"ema": 0.0, "init": "scratch"}  # work directories from before the setting
    diff = {k: (old.get(k, defaults.get(k)), s[k]) for k in _STORED
            if norm(k, old.get(k, defaults.get(k))) != norm(k, s[k])}
    if diff:
        raise SystemExit(f"{work} holds a run with other settings {diff} (stored, requested); "
                         "choose another --work or delete it")
