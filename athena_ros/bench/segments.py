"""``python -m athena_ros.bench.segments``: curation inside a demonstration, measured (issue 37).

Per seed (resumable: every stage writes into ``WORK/seed<k>/`` and is skipped when there):

1. the segment pool (``--recipe``, default ``config/sim_pool_segments.yaml``: 4 tasks x 50
   demos, 36% with one local defect), planned at the seed;
2. the full-data policy fine-tuned from the pretrained base (``--init base``) and labeled
   curation rollouts (``--rollouts`` per task, two disjoint halves), by
   :func:`athena_ros.bench.decompose.prepare`;
3. ATHENA's ``--granularity segment`` curation at ``--rho`` (the share of frames removed;
   the segmenter's ``--smooth``, ``--merge-gap``, ``--min-stretch``) and its per-timestep
   contributions (``curation/segment.json``, ``curation/timesteps.npz``);
4. the frame-level location AUC per defect kind of ATHENA's frame utility and of two trivial
   per-frame baselines (:mod:`athena_ros.bench.segments_arms`);
5. with ``--retrain``: four policies fine-tuned from the base with the same budget and seed on
   full data, the segment-trimmed demos, the weighted frames and whole-demo removal by the
   same scores at the same share of frames, each evaluated on the same episodes
   (``--eval-episodes`` per task, seed ``quality_defs.EVAL_SEED``: paired).

Settings are chosen on development seeds (``--seeds`` >= 100); evaluation seeds (0-99) are
refused unless ``--evaluation`` says the run is the pre-registered one (RESULTS.md,
"Curation inside a demonstration (issue 37)").
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np

from . import common
from .segments_arms import ARMS, SCORES

logger = logging.getLogger(__name__)
HEADING = "Curation inside a demonstration (issue 37)"

DEFAULTS: dict[str, Any] = {
    "recipe": "config/sim_pool_segments.yaml", "tasks": None, "demos": 50, "rollouts": 10,
    "preset": "small", "steps": 2000, "batch_size": 128, "eval_episodes": 25, "rho": 0.05,
    "smooth": 5, "merge_gap": 0, "min_stretch": 0, "init": "base",
    "influence": "config/influence.yaml"}
TINY = {"tasks": ["lift_right", "transfer_cube"], "demos": 5, "rollouts": 2, "preset": "tiny",
        "steps": 30, "batch_size": 16, "eval_episodes": 2, "init": "scratch"}
_FLAGS = ("recipe", "tasks", "demos", "rollouts", "preset", "steps", "batch_size",
          "eval_episodes", "rho", "smooth", "merge_gap", "min_stretch", "init", "influence")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seeds", type=int, nargs="+", default=[100, 101, 102],
                        help="Development seeds (>= 100); 0-99 only with --evaluation.")
    parser.add_argument("--evaluation", action="store_true",
                        help="The pre-registered evaluation run: seeds 0-99 allowed.")
    parser.add_argument("--work", default=None, help="Work directory (resumable).")
    parser.add_argument("--out", default=None, help="JSON result (default WORK/segments.json).")
    parser.add_argument("--results", default="", help="RESULTS.md to write the tables into.")
    parser.add_argument("--retrain", action="store_true",
                        help="Also retrain and evaluate the four training sets.")
    parser.add_argument("--arms", nargs="+", choices=ARMS, default=list(ARMS),
                        help="With --retrain: the arms this process trains and evaluates "
                             "(several processes side by side; the seed's row is written "
                             "once every arm's evaluation exists).")
    parser.add_argument("--relocate", action="store_true",
                        help="With --report-only: recompute each finished seed's location "
                             "AUC from its stored curation (the demos are read again).")
    parser.add_argument("--tiny", action="store_true", help="Smoke-test sizes.")
    parser.add_argument("--report-only", action="store_true",
                        help="Only aggregate the seeds the work directory holds.")
    for flag in _FLAGS:
        kind = type(DEFAULTS[flag]) if DEFAULTS[flag] is not None else str
        parser.add_argument(f"--{flag.replace('_', '-')}", type=kind, default=None,
                            nargs="+" if flag == "tasks" else None)


def settings(args: argparse.Namespace) -> dict[str, Any]:
    from athena_ros.sim.recipes import load_recipe

    s = {**DEFAULTS, **(TINY if args.tiny else {})}
    s.update({k: getattr(args, k) for k in _FLAGS if getattr(args, k, None) is not None})
    if (bad := [x for x in args.seeds if x < 100]) and not args.evaluation:
        raise SystemExit(f"bench segments: seeds {bad} are evaluation seeds (0-99); choose "
                         "development seeds >= 100, or --evaluation for the pre-registered run")
    if args.evaluation and (dev := [x for x in args.seeds if x >= 100]):
        raise SystemExit(f"bench segments --evaluation: seeds {dev} are development seeds")
    r = load_recipe(s["recipe"])
    tasks = list(s["tasks"] or r.tasks)
    if unknown := [t for t in tasks if t not in r.tasks]:
        raise SystemExit(f"bench segments: tasks {unknown} are not in {r.path}")
    return {**s, "tasks": tasks, "mix": r.path, "harmful": list(r.harmful),
            "seeds": list(args.seeds), "retrain": bool(args.retrain),
            "arms": list(getattr(args, "arms", None) or ARMS),
            "work": str(args.work or f"build/bench/segments{'_tiny' if args.tiny else ''}"),
            # decompose.prepare's names: two rollout halves, one checkpoint kept
            "prep_rollouts": math.ceil(s["rollouts"] / 2), "checkpoints": 1,
            "checkpoint_every": s["steps"]}


def _init_path(s: dict[str, Any]) -> str | None:
    from athena_ros.policy.base import resolve_init

    path = resolve_init(s["init"], progress=False, say=logger.warning)
    return None if path is None else str(path)


def params_of(s: dict[str, Any]) -> Any:
    from athena_ros.curation.segment import SegmentParams

    return SegmentParams(smooth=s["smooth"], min_length=max(1, s["min_stretch"]),
                         merge_gap=s["merge_gap"])


def curate_segment(seed_dir: Path, s: dict[str, Any], seed: int) -> tuple[dict, Any]:
    """ATHENA's segment curation of the seed's pool (made once): result dict and timesteps."""
    from athena_ros.curation.job import curate
    from athena_ros.curation.stretches import Timesteps
    from athena_ros.influence.config import InfluenceConfig

    out, ts = seed_dir / "curation" / "segment.json", seed_dir / "curation" / "timesteps.npz"
    if not (out.exists() and ts.exists()):
        cfg = InfluenceConfig.from_yaml(s["influence"])
        root = seed_dir / "features"
        cfg = dataclasses.replace(
            cfg, store=dataclasses.replace(cfg.store, root=str(root.resolve())),
            curation=dataclasses.replace(cfg.curation, seed=seed))
        outcome = curate(seed_dir / "data", "athena", s["rho"], checkpoint=seed_dir / "ckpt" /
                         "full", config=cfg, report=seed_dir / "curation",
                         granularity="segment", segment=params_of(s))
        ts.parent.mkdir(parents=True, exist_ok=True)
        outcome.timestep_data.save(ts)
        common.write_json(out, outcome.to_dict())
        shutil.rmtree(root, ignore_errors=True)  # the features are large; S is not needed
    return json.loads(out.read_text()), Timesteps.load(ts)


def demos_of(seed_dir: Path) -> list[Any]:
    """The seed's demos, read as the curation read them (the full policy's spec)."""
    from athena_ros.episodes import load_episodes
    from athena_ros.episodes.facts import KIND_DEMO
    from athena_ros.policy.checkpoint import read_spec

    demos, bad = load_episodes(seed_dir / "data", kind=KIND_DEMO,
                               spec=read_spec(seed_dir / "ckpt" / "full"))
    if bad:
        raise RuntimeError(f"{seed_dir}: unreadable demos {[b.error for b in bad][:3]}")
    return demos


def locate(demos: list[Any], result: dict, timesteps: Any, s: dict[str, Any]) -> dict:
    """The location AUC of every per-frame score, and the pool's defective share."""
    from .segment_auc import truth_of
    from .segments_arms import frame_scores, location

    ids = [d["episode_id"] for d in result["demos"]]
    by_id = {e.episode_id: e for e in demos}
    for e in ids:
        if len(timesteps.of(e)[0]) != by_id[e].length:
            raise RuntimeError(f"{e}: per-timestep contributions and frames differ")
    truth, kinds = truth_of(by_id[e] for e in ids)
    scores = frame_scores(timesteps, ids, s["smooth"], {e: by_id[e].actions for e in ids},
                          {e: by_id[e].task for e in ids})
    frames = sum(by_id[e].length for e in ids)
    bad = sum(b - a for r in truth.values() for a, b in r)
    loc = location(scores, truth, kinds)
    per_task: dict[str, dict[str, float]] = {}
    for name, v in loc.items():
        for task in sorted({by_id[e].task for e in v["per_demo"]}):
            got = [a for e, a in v["per_demo"].items() if by_id[e].task == task]
            per_task.setdefault(name, {})[task] = float(np.mean(got))
    return {"location": loc, "location_per_task": per_task, "frames": frames,
            "defective_share": bad / frames, "local_demos": len(truth)}


def arm_name(arm: str, rho: float) -> str:
    """The files of one arm at ``rho`` (``full`` has none: it is the curation policy)."""
    return arm if arm == "full" else f"{arm}_{rho:g}"


def train_arm(seed_dir: Path, s: dict[str, Any], seed: int, name: str, result: dict,
              demos: list[Any]) -> float:
    """Fine-tune one arm's policy into ``ckpt/<name>`` with the full policy's budget."""
    from athena_ros.curation import trim
    from athena_ros.policy.checkpoint import read_config
    from athena_ros.policy.config import PRESETS, PolicyConfig, TrainConfig
    from athena_ros.policy.train import train_policy

    out = seed_dir / "ckpt" / name
    if (out / "config.json").exists() and read_config(out).get("step") == s["steps"]:
        return float(read_config(out)["train_seconds"])
    sel = trim.selection(result, chunk_of(seed_dir))
    chosen = [e for e in demos if e.episode_id in set(sel.demos)]
    kept = trim.kept_frames(sel, chosen)
    train_policy(chosen, out, PolicyConfig(**PRESETS[s["preset"]], tasks=tuple(s["tasks"])),
                 TrainConfig(steps=s["steps"], batch_size=s["batch_size"], seed=seed,
                             threads=1),
                 resume=True, progress=False, init=s.get("init_path"),
                 meta={"curation": {"arm": name, **trim.summary(sel, kept)}}, kept=kept)
    return float(read_config(out)["train_seconds"])


def chunk_of(seed_dir: Path) -> int:
    from athena_ros.policy.checkpoint import read_policy_config

    return read_policy_config(seed_dir / "ckpt" / "full").horizon


def retrain(seed_dir: Path, s: dict[str, Any], seed: int, result: dict, timesteps: Any,
            demos: list[Any]) -> dict[str, Any]:
    """Each arm at ``s["rho"]`` trained (but ``full``) and evaluated on the same episodes."""
    from athena_ros.curation.segment import frame_utility
    from athena_ros.policy.evaluate import evaluate

    from .quality_defs import EVAL_BATCH, EVAL_SEED
    from .segments_arms import arm_results, removed_share

    lengths = {e.episode_id: e.length for e in demos}
    ids = [d["episode_id"] for d in result["demos"]]
    params = params_of(s)
    params = dataclasses.replace(params, min_length=max(params.min_length, chunk_of(seed_dir)))
    arms = arm_results(result, frame_utility(timesteps, ids, "mii"), lengths, params,
                       s["rho"], {e.episode_id: e.timestamps_ns for e in demos})
    out: dict[str, Any] = {"rho": s["rho"], "share_removed": {}, "success": {},
                           "per_task": {}, "seconds": {}}
    for arm in ARMS:
        name = arm_name(arm, s["rho"])
        common.write_json(seed_dir / "arms" / f"{name}.json", arms[arm])
        out["share_removed"][arm] = removed_share(arms[arm], lengths)
        path = seed_dir / "eval" / f"{name}.json"
        if not path.exists() and arm not in s["arms"]:
            out["missing"] = [*out.get("missing", []), arm]  # another process's arm
            continue
        if not path.exists():
            t0, c0 = time.monotonic(), common.cpu_seconds()
            if arm != "full":
                train_arm(seed_dir, s, seed, name, arms[arm], demos)
            ev = evaluate(seed_dir / "ckpt" / name, s["tasks"], s["eval_episodes"],
                          seed=EVAL_SEED, workers=1, progress=False,
                          batch=min(EVAL_BATCH, s["eval_episodes"]))
            ev.update(seconds=time.monotonic() - t0, cpu_seconds=common.cpu_seconds() - c0)
            common.write_json(path, ev)
        ev = json.loads(path.read_text())
        out["success"][arm] = ev["mean_success"]
        out["per_task"][arm] = {t: v["success_rate"] for t, v in ev["tasks"].items()}
        out["seconds"][arm] = {"wall": ev.get("seconds"), "cpu": ev.get("cpu_seconds")}
    return out


def rollout_success(seed_dir: Path) -> dict[str, Any]:
    """The curation rollouts' success: mean and per task."""
    got = json.loads((seed_dir / "rollouts.json").read_text())
    return {"rollout_success": got.get("mean_success"), "rollout_success_per_task": {
        t: v["success_rate"] for t, v in got.get("tasks", {}).items()}}


def run_seed(s: dict[str, Any], seed: int) -> dict[str, Any]:
    from .decompose import prepare

    seed_dir = Path(s["work"]) / f"seed{seed}"
    path = seed_dir / (f"segments_retrain_{s['rho']:g}.json" if s["retrain"]
                       else "segments.json")
    if path.exists():
        return json.loads(path.read_text())
    t0, c0 = time.monotonic(), common.cpu_seconds()
    times = prepare(seed_dir, {**s, "rollouts": s["prep_rollouts"]}, seed)
    result, timesteps = curate_segment(seed_dir, s, seed)
    demos = demos_of(seed_dir)
    row = {"seed": seed, "prepare_seconds": times, "curation_seconds": result.get("seconds"),
           **rollout_success(seed_dir), **locate(demos, result, timesteps, s)}
    row["prep_wall_s"], row["prep_cpu_s"] = time.monotonic() - t0, common.cpu_seconds() - c0
    if s["retrain"]:
        row["retrain"] = retrain(seed_dir, s, seed, result, timesteps, demos)
    row["wall_s"], row["cpu_s"] = time.monotonic() - t0, common.cpu_seconds() - c0
    if "missing" in row.get("retrain", {}):
        logger.info("seed %d: arms %s not evaluated yet: no row written", seed,
                    row["retrain"]["missing"])
        return row
    common.write_json(path, row)
    return row


def markdown(per_seed: dict[int, dict[str, Any]]) -> str:
    from .segments_arms import paired_table

    seeds = sorted(per_seed)
    kinds = sorted({k for r in per_seed.values() for k in
                    r["location"]["athena"]["per_kind"]})

    def cell(vals: list[float | None]) -> str:
        got = [v for v in vals if v is not None]
        return "-" if not got else (f"{np.mean(got):.2f} / {min(got):.2f} ("
                                    + " / ".join("-" if v is None else f"{v:.2f}" for v in vals)
                                    + ")")

    rows = []
    for name in SCORES:
        loc = [per_seed[k]["location"][name] for k in seeds]
        rows.append([name, cell([x["auc"] for x in loc]),
                     *[cell([x["per_kind"].get(kind, {}).get("auc") for x in loc])
                       for kind in kinds]])
    text = common.markdown_table(["per-frame score", "AUC (mean of kinds): mean / worst "
                                  "(per seed)", *kinds], rows)
    text += ("\n\nSeeds " + " / ".join(map(str, seeds)) + "; defective share of frames "
             + " / ".join(f"{per_seed[k]['defective_share']:.3f}" for k in seeds)
             + "; curation rollouts' success "
             + " / ".join(f"{per_seed[k]['rollout_success']:.2f}" for k in seeds)
             + "; wall / CPU min of the process that wrote each seed's row "
             + " / ".join(f"{per_seed[k]['wall_s'] / 60:.0f}/{per_seed[k]['cpu_s'] / 60:.0f}"
                          for k in seeds) + ".")
    text += per_task_table(per_seed, cell)
    evals = {k: r["retrain"]["success"] for k, r in per_seed.items() if "retrain" in r}
    if evals:
        t = paired_table(evals)
        rows = [[a, f"{v['mean']:.3f}", " / ".join(f"{v['per_seed'][k]:.2f}" for k in sorted(
            v["per_seed"])), " / ".join(f"{per_seed[k]['retrain']['share_removed'][a]:.3f}"
                                       for k in sorted(v["per_seed"]))]
                for a, v in t["arms"].items()]
        text += "\n\n" + common.markdown_table(
            ["training set", "success: mean", "per seed", "share of frames removed"], rows)
        rows = [[k, v["seeds"], f"{v['mean']:+.3f}",
                 "-" if v["t95"] is None else f"[{v['t95'][0]:+.3f}, {v['t95'][1]:+.3f}]"]
                for k, v in t["paired"].items() if v]
        text += "\n\n" + common.markdown_table(["paired difference", "seeds", "mean",
                                                "95% t-interval"], rows)
        cost = {k: sum((v.get("cpu") or 0) for v in per_seed[k]["retrain"]["seconds"].values())
                for k in evals}
        text += ("\n\nrho " + " / ".join(f"{per_seed[k]['retrain']['rho']:g}" for k in evals)
                 + "; CPU min of the arms' training + evaluation per seed "
                 + " / ".join(f"{v / 60:.0f}" for v in cost.values()) + ".")
    return text


def per_task_table(per_seed: dict[int, dict[str, Any]], cell: Any) -> str:
    """Each score's location AUC per task (all kinds' demos), beside the curation
    rollouts' success on the task; empty for rows made before it was recorded."""
    seeds = [k for k in sorted(per_seed) if "location_per_task" in per_seed[k]]
    if not seeds:
        return ""
    tasks = sorted({t for k in seeds for t in per_seed[k]["location_per_task"]["athena"]})
    rows = [[name, *[cell([per_seed[k]["location_per_task"][name].get(t) for k in seeds])
                     for t in tasks]] for name in SCORES]
    rows.append(["curation rollouts' success", *[cell([per_seed[k].get(
        "rollout_success_per_task", {}).get(t) for k in seeds]) for t in tasks]])
    return ("\n\nPer task (mean over the task's local-defect demos, all kinds):\n\n"
            + common.markdown_table(["per-frame score", *tasks], rows))


def run(args: argparse.Namespace) -> int:
    import torch

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: "
                        "%(message)s", datefmt="%H:%M:%S")
    torch.set_num_threads(1)
    s = settings(args)
    work = Path(s["work"])
    work.mkdir(parents=True, exist_ok=True)
    if not args.report_only:
        s["init_path"] = _init_path(s)
    per_seed = {}
    for seed in s["seeds"]:
        d = work / f"seed{seed}"
        if args.report_only:
            for name in (f"segments_retrain_{s['rho']:g}.json", "segments.json"):
                if (d / name).exists():
                    per_seed[seed] = json.loads((d / name).read_text())
                    if args.relocate:
                        per_seed[seed].update(locate(demos_of(d), *curate_segment(d, s, seed),
                                                     s), **rollout_success(d))
                        common.write_json(d / name, per_seed[seed])
                    break
            continue
        per_seed[seed] = run_seed(s, seed)
    text = markdown(per_seed) if per_seed else "no seed finished"
    common.write_json(args.out or work / "segments.json",
                      {**common.header(common.command_line()), "settings": s,
                       "per_seed": per_seed})
    print(text)
    if args.results and per_seed:
        sub = "Retrained comparison" if s["retrain"] else "Location AUC"
        common.update_subsection(args.results, HEADING, sub + (" (evaluation seeds)" if
                                 args.evaluation else " (development seeds)"), text)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
