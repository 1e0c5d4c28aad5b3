"""``athena-ros bench decompose``: where the noise of the influence scores comes from.

On development seeds (never the evaluation seeds), the scores of ATHENA (MII) and Global are
recomputed with one noise source changed at a time, everything else held fixed:

* draws: D disjoint sets of M (tau, eps) draws (``featurize.seed`` 0..D-1). A feature is the
  gradient of the mean over a sample's draws, so averaging the per-sample features of several
  sets *is* a featurization with the union of their draws: the sets also give 2M and D*M;
* rollouts: the curation rollouts' second, disjoint set of the same size (seeds continue the
  first), and bootstrap resamples of each task's rollouts (rows of S; features unchanged);
* training seed: another policy trained on the same data with another seed, scored against
  the same rollouts;
* checkpoint: the last K checkpoints of the training run (every E steps), same rollouts.

The paper's regime (``bench.decompose_regime``): ``--recipe`` takes the pool from a recipe
(a per-task subset of ``--demos`` at each seed) and ``--init scratch base`` trains every policy
from scratch and fine-tuned from the pretrained base, side by side under ``WORK/<init>/``.

Per source, ``bench.decompose_stats`` gives the Spearman correlation of the scores between
members and the spread of the harmful-demo AUC with length controlled; then the
noise-removing options (more draws, more rollouts, checkpoint and seed ensembles) per seed.

The preparation is the quick mode's of ``bench quality`` (same data, policy and rollout seeds,
so the 20-rollout, M = 4 ranking is the quick mode's ATHENA ranking). Every stage writes its
output into the work directory and is skipped when it exists; feature stores are deleted once
a model's score matrices S are saved (they are large, the matrices small).
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import time
from pathlib import Path
from typing import Any

from . import common

logger = logging.getLogger(__name__)

#: The settings of a run; ``--tiny`` is the smoke test's.
DEFAULTS: dict[str, Any] = {
    "tasks": ["lift_right", "lift_left", "place_on_target"], "demos": 50, "rollouts": 20,
    "preset": "small", "steps": 6000, "batch_size": 128, "draws": 4, "draw_sets": 2,
    "checkpoints": 3, "checkpoint_every": 500, "train_seeds": 2, "bootstrap": 50,
}
TINY = {"tasks": ["lift_right", "lift_left"], "demos": 4, "rollouts": 2, "preset": "tiny",
        "steps": 30, "batch_size": 16, "draws": 2, "draw_sets": 2, "checkpoints": 2,
        "checkpoint_every": 10, "train_seeds": 2, "bootstrap": 4}
_FLAGS = ("tasks", "demos", "rollouts", "steps", "draws", "draw_sets", "checkpoints",
          "checkpoint_every", "train_seeds", "bootstrap")
#: Offset of the extra training seeds from the dataset seed (far from any dataset seed).
TRAIN_SEED_OFFSET = 10_000


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from .quality_defs import DEV_SEEDS

    parser.add_argument("--out", default="build/bench/decompose.json", help="JSON result path.")
    parser.add_argument("--results", default="",
                        help="Markdown file whose 'Where the noise comes from' section is "
                             "rewritten ('' = none).")
    parser.add_argument("--dev-seeds", type=int, nargs="+", default=list(DEV_SEEDS),
                        help="Development seeds (>= 100; the evaluation seeds are refused).")
    parser.add_argument("--work", default=None,
                        help="Work directory (resumable); default build/bench/decompose[_tiny].")
    parser.add_argument("--tiny", action="store_true", help="Smoke-test sizes (seconds).")
    parser.add_argument("--tasks", nargs="+", default=None)
    parser.add_argument("--demos", type=int, default=None, help="Demos per task.")
    parser.add_argument("--rollouts", type=int, default=None,
                        help="Curation rollouts per task of one set (two disjoint sets run).")
    parser.add_argument("--steps", type=int, default=None, help="Training steps per policy.")
    parser.add_argument("--draws", type=int, default=None, help="M: draws per sample of a set.")
    parser.add_argument("--draw-sets", type=int, default=None,
                        help="Disjoint draw sets featurized on the full-data policy.")
    parser.add_argument("--checkpoints", type=int, default=None,
                        help="K: last checkpoints of the training run scored.")
    parser.add_argument("--checkpoint-every", type=int, default=None,
                        help="Steps between the kept checkpoints.")
    parser.add_argument("--train-seeds", type=int, default=None,
                        help="Policies trained on the same data with different seeds.")
    parser.add_argument("--bootstrap", type=int, default=None, help="Rollout resamples.")
    parser.add_argument("--influence", default="config/influence.yaml",
                        help="Influence config (its projection, RTA and MII options).")
    parser.add_argument("--report-only", action="store_true",
                        help="Only aggregate what the work directory holds.")
    parser.add_argument("--recipe", default=None,
                        help="Pool recipe (e.g. config/sim_pool_multitask.yaml): its tasks, "
                             "defect mix and harmful kinds; --demos per task are planned at "
                             "each development seed.")
    parser.add_argument("--init", nargs="+", default=None, metavar="INIT",
                        help="Where every training starts: scratch, base (the --base-recipe's "
                             "base, built into the cache when absent), a recipe YAML, a base "
                             "key or a checkpoint directory; several run one after the other, "
                             "each under WORK/<init>/, and are reported side by side.")
    parser.add_argument("--base-recipe", default=None,
                        help="Pretraining recipe that --init base means (default "
                             "config/pretrain.yaml).")


def settings(args: argparse.Namespace) -> dict[str, Any]:
    s = {**DEFAULTS, **(TINY if args.tiny else {})}
    s.update({k: getattr(args, k) for k in _FLAGS if getattr(args, k, None) is not None})
    bad = [x for x in args.dev_seeds if x < 100]
    if bad:
        raise SystemExit(f"bench decompose: seeds {bad} are evaluation seeds (0-99 are kept for "
                         "evaluation); choose development seeds >= 100")
    from athena_ros.sim.dataset import default_config_path

    s.update(seeds=list(args.dev_seeds), influence=str(args.influence),
             mix=str(default_config_path()),
             work=str(args.work or f"build/bench/decompose{'_tiny' if args.tiny else ''}"))
    if getattr(args, "recipe", None):
        from .decompose_regime import recipe_settings

        s.update(recipe_settings(args.recipe, args.tasks))
    return s


def _train(data: Path, out: Path, s: dict[str, Any], seed: int, keep: int,
           episodes: list[Any] | None = None) -> float:
    """Train one policy on every demo of ``data``, keeping its last ``keep`` checkpoints
    (only the parameters matching ``s["trainable"]`` when given: ``bench.ensembles``' heads;
    ``episodes``: the demos of ``data`` already loaded with the start's spec)."""
    from athena_ros.episodes import load_episodes
    from athena_ros.episodes.facts import KIND_DEMO
    from athena_ros.policy.checkpoint import read_config, read_spec
    from athena_ros.policy.config import PRESETS, PolicyConfig, TrainConfig
    from athena_ros.policy.train import train_policy

    if (out / "config.json").exists() and read_config(out).get("step") == s["steps"]:
        return float(read_config(out)["train_seconds"])
    init = s.get("init_path")  # fine-tuning: the base's architecture, spec and vocabulary
    spec = {"spec": read_spec(init)} if init else {}
    if episodes is None:
        episodes, _ = load_episodes(data, kind=KIND_DEMO, **spec)
    train_policy(episodes, out, PolicyConfig(**PRESETS[s["preset"]], tasks=tuple(s["tasks"])),
                 TrainConfig(steps=s["steps"], batch_size=s["batch_size"], seed=seed, threads=1,
                             checkpoint_every=s["checkpoint_every"], keep_checkpoints=keep,
                             trainable=tuple(s.get("trainable") or ())),
                 resume=True, progress=False, init=init)
    return float(read_config(out)["train_seconds"])


def prepare(seed_dir: Path, s: dict[str, Any], seed: int) -> dict[str, Any]:
    """Dataset, the full-data policy (its last K checkpoints kept) and two rollout sets."""
    from athena_ros.policy.evaluate import evaluate

    from .quality_defs import ROLLOUT_SEED_BASE
    from .quality_jobs import _dataset, write_json

    marker = seed_dir / "prepared.json"
    if marker.exists():
        return json.loads(marker.read_text())
    data, t0 = seed_dir / "data", time.monotonic()
    _dataset({**s, "seed": seed, "dataset": None}, data)
    times = {"record": time.monotonic() - t0}
    times["train_full"] = _train(data, seed_dir / "ckpt" / "full", s, seed, s["checkpoints"])
    if not (seed_dir / "rollouts.json").exists():
        for old in data.glob("rollout-*"):  # an interrupted earlier attempt
            shutil.rmtree(old)
        t1 = time.monotonic()
        # the first set's seeds are bench quality's; the second set continues them
        result = evaluate(seed_dir / "ckpt" / "full", s["tasks"], 2 * s["rollouts"],
                          seed=ROLLOUT_SEED_BASE + 1000 * seed, workers=1, save_rollouts=data,
                          progress=False)
        result["seconds"] = time.monotonic() - t1
        write_json(seed_dir / "rollouts.json", result)
    times["rollouts"] = json.loads((seed_dir / "rollouts.json").read_text()).get("seconds")
    write_json(marker, times)
    return times


def models(seed_dir: Path, s: dict[str, Any]) -> dict[str, tuple[Path, list[int]]]:
    """Model name -> (checkpoint directory, draw sets featurized on it)."""
    from athena_ros.policy.history import history

    full = seed_dir / "ckpt" / "full"
    out = {"full": (full, list(range(s["draw_sets"])))}
    for k in range(1, s["train_seeds"]):  # before the checkpoints: the first figure asked
        out[f"seed{k}"] = (seed_dir / "ckpt" / f"seed{k}", [0])
    for path in history(full, s["checkpoints"])[:-1]:  # the newest copy is ``full`` itself
        out[path.name] = (path, [0])
    return out


def score_matrices(seed_dir: Path, s: dict[str, Any], name: str, ckpt: Path,
                   draw_sets: list[int]) -> None:
    """S[j, i] of model ``name`` for each draw set and for the unions of the sets (first two,
    last two, all), saved as ``S/<name>_d<sets>.npz``; the model's features are then deleted."""
    from .decompose_stats import union_names

    wanted = [f"{name}_d{k}" for k in draw_sets] + [f"{name}_d{u}" for u in
                                                   union_names(draw_sets)]
    if all((seed_dir / "S" / f"{w}.npz").exists() for w in wanted):
        return
    from .decompose_scores import featurized_s, union_s

    root = seed_dir / "features" / name
    stores = {}
    for k in draw_sets:
        stores[k] = featurized_s(seed_dir, s, ckpt, k, root, seed_dir / "S" / f"{name}_d{k}.npz")
    for u in union_names(draw_sets):
        union_s([stores[int(c)] for c in u], s, seed_dir, seed_dir / "S" / f"{name}_d{u}.npz")
    shutil.rmtree(root, ignore_errors=True)


def run_seed(work: Path, s: dict[str, Any], seed: int) -> dict[str, Any]:
    from .decompose_stats import seed_study

    seed_dir = work / f"seed{seed}"
    result_path = seed_dir / "decompose.json"
    times = prepare(seed_dir, s, seed)
    for name, (ckpt, sets) in models(seed_dir, s).items():
        t0 = time.monotonic()
        if name.startswith("seed"):  # the other training seeds: the same data and budget
            k = int(name[len("seed"):])
            times[f"train_{name}"] = _train(seed_dir / "data", ckpt, s,
                                            seed + TRAIN_SEED_OFFSET * k, 1)
        score_matrices(seed_dir, s, name, ckpt, sets)
        logger.info("seed %d: model %s scored in %.0f s", seed, name, time.monotonic() - t0)
    result = {"seed": seed, "prepare_seconds": times, **seed_study(seed_dir, s, seed)}
    if s.get("recipe") or s.get("init"):
        from .decompose_regime import seed_extras

        result["regime"] = seed_extras(seed_dir, s)
    common.write_json(result_path, result)
    return result


def run(args: argparse.Namespace) -> int:
    import torch

    from .decompose_regime import init_settings, side_by_side

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: "
                        "%(message)s", datefmt="%H:%M:%S")
    torch.set_num_threads(1)
    s = settings(args)
    if not args.init:
        return _run_one(args, init_settings(s, None, None), args.out, args.results)
    payloads = {}
    for init in args.init:
        one = init_settings(s, init, args.base_recipe, resolve=not args.report_only)
        out = Path(one["work"]) / "decompose.json"
        _run_one(args, one, out, "")
        payloads[Path(one["work"]).name] = json.loads(out.read_text())
    data, text = side_by_side(payloads)
    common.write_json(args.out, {**common.header(common.command_line()), "settings": s,
                                 "inits": list(payloads), "side_by_side": data})
    print(text)
    if args.results:
        common.update_section(args.results, "The paper's regime: side by side", text)
    return 0


def _run_one(args: argparse.Namespace, s: dict[str, Any], out: str | Path, results: str) -> int:
    from .decompose_stats import aggregate, markdown

    work = Path(s["work"])
    work.mkdir(parents=True, exist_ok=True)
    stored = work / "decompose_settings.json"
    # more seeds, draw sets, resamples or training seeds only add outputs; the rest shapes
    # the stored ones
    free = ("seeds", "draw_sets", "bootstrap", "train_seeds")
    old = json.loads(stored.read_text()) if stored.exists() else {}
    if s.get("init_path") == "stored":  # a report: the base the study was run with
        s = {**s, **{k: old.get(k) for k in ("init_path", "init_from", "base_key")}}
    if diff := {k: (old.get(k), s[k]) for k in s if old and k not in free and old.get(k) != s[k]}:
        raise SystemExit(f"{work} holds a study with other settings {diff}; choose another "
                         "--work or delete it")
    stored.write_text(json.dumps({k: v for k, v in s.items() if k not in free}, indent=1) + "\n")
    t0 = time.monotonic()
    per_seed = {}
    for seed in s["seeds"]:
        path = work / f"seed{seed}" / "decompose.json"
        if args.report_only:  # the statistics of whatever score matrices exist
            from .decompose_stats import seed_study

            if (work / f"seed{seed}" / "S" / "full_d0.npz").exists():
                per_seed[seed] = {"seed": seed, **seed_study(work / f"seed{seed}", s, seed)}
                if s.get("recipe") or s.get("init"):
                    from .decompose_regime import seed_extras

                    per_seed[seed]["regime"] = seed_extras(work / f"seed{seed}", s)
            elif path.exists():
                per_seed[seed] = json.loads(path.read_text())
            continue
        per_seed[seed] = run_seed(work, s, seed)
    costs = work / "draw_costs.json"
    if not costs.exists() and not args.report_only and per_seed:
        from .decompose_scores import draw_costs

        common.write_json(costs, draw_costs(work / f"seed{s['seeds'][0]}", s))
    payload = {**common.header(common.command_line()), "settings": s,
               "draw_costs": json.loads(costs.read_text()) if costs.exists() else None,
               "wall_seconds": time.monotonic() - t0, "per_seed": per_seed,
               **aggregate(per_seed)}
    common.write_json(out, payload)
    text = markdown(payload)
    print(text)
    if results:
        common.update_section(results, "Where the noise comes from", text)
    return 0



