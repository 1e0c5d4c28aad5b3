"""Cheap ensembles from one base (issue 34 item 4): the harmful-demo AUC and the cost of
one full fine-tune, two full fine-tunes, and K last-layers heads fine-tuned from the same base.

``python -m athena_ros.bench.ensembles SEED_DIR...`` reads seed directories of ``bench
decompose`` run with ``--init`` (their demos, set-A rollouts, full-data fine-tune ``ckpt/full``,
second training seed ``ckpt/seed1`` and score matrices ``S/``; the study's
``decompose_settings.json`` one level up, which names the base) and adds, under
``SEED_DIR/ensembles/``:

* ``ckpt/head<k>``: a fine-tune from the base with only ``--trainable`` trained (``last``: the
  last FiLM block and the output layer), the rest frozen at the base; training seed dataset
  seed + ``HEAD_SEED_OFFSET`` + k; the budget and optimizer of the study's trainings;
* ``S/head<k>.npz``: its score matrix, the influence taken over its trained layers only
  (``projection.layers``; the rest of the study's influence config unchanged).

With ``--full-last-layers`` the full fine-tunes are also scored over the heads' layers only
(``S/full_last.npz``, ``S/seed1_last.npz``: a diagnostic, the layers against the heads'
training). ``--merge`` makes one table from the JSON of runs made side by side (one per seed).

Each stage is skipped when its output exists (a killed run resumes). An ensemble's demo scores
are its members' MII scores standardized within task and averaged
(:func:`athena_ros.influence.ensemble.ensemble_scores`); the AUC within strata per harmful kind
is ``bench.decompose_regime``'s. The cost of a member is its checkpoint's ``train_cpu_seconds``
and its score matrix's influence CPU seconds (featurization, Hessian, scores).
"""

from __future__ import annotations

import argparse
import fnmatch
import itertools
import json
import logging
import shutil
from pathlib import Path
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

#: Offset of the heads' training seeds from the dataset seed (the study's use 0 and 10000).
HEAD_SEED_OFFSET = 20_000
#: The options' reference: the shipped single full fine-tune.
REFERENCE = "one full fine-tune"


def head_patterns(base: Path, trainable: str) -> tuple[str, ...]:
    """Parameter patterns of a head: ``last`` is the base's last block and output layer."""
    if trainable != "last":
        return tuple(p.strip() for p in trainable.split(",") if p.strip())
    from athena_ros.policy.checkpoint import read_policy_config

    return (f"blocks.{read_policy_config(base).blocks - 1}.*", "out.*")


def head_layers(base: Path, patterns: tuple[str, ...]) -> list[str]:
    """Names of the base's modules whose own parameters a head trains (the projected layers)."""
    from athena_ros.policy.adapter import FlowMatchingAdapter

    model = FlowMatchingAdapter.from_checkpoint(str(base)).model
    out = []
    for name, module in model.named_modules():
        own = [f"{name}.{p}" for p, _ in module.named_parameters(recurse=False)]
        if own and all(any(fnmatch.fnmatchcase(n, p) for p in patterns) for n in own):
            out.append(name)
    if not out:
        raise SystemExit(f"bench ensembles: {list(patterns)} trains no whole layer of {base}")
    return out


def head_settings(seed_dir: Path, s: dict[str, Any], layers: list[str]) -> dict[str, Any]:
    """The study's settings with an influence config projecting ``layers`` only."""
    import yaml

    cfg = yaml.safe_load(Path(s["influence"]).read_text(encoding="utf8"))
    cfg["projection"] = {**cfg.get("projection", {}), "layers": layers, "exclude": []}
    path = seed_dir / "ensembles" / "influence_heads.yaml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(f"# {s['influence']} with the heads' layers projected\n"
                    + yaml.safe_dump(cfg, sort_keys=False), encoding="utf8")
    return {**s, "influence": str(path)}


def seed_of(seed_dir: Path) -> int:
    return int(seed_dir.name.removeprefix("seed"))


def make_heads(seed_dir: Path, s: dict[str, Any], heads: int, trainable: str,
               steps: int | None, full_last: bool = False) -> list[str]:
    """Train and score the heads (each skipped when done); their member names. With
    ``full_last``, also the full fine-tunes (``ckpt/full``, ``ckpt/seed1``) scored over the heads'
    layers only (``full_last``, ``seed1_last``)."""
    from .decompose import _train
    from .decompose_scores import featurized_s

    base = Path(s["init_path"])
    patterns = head_patterns(base, trainable)
    hs = head_settings(seed_dir, s, head_layers(base, patterns))
    train_s = {**s, "trainable": list(patterns), "steps": steps or s["steps"]}
    names, episodes = [], None
    for k in range(heads):
        name, ckpt = f"head{k}", seed_dir / "ensembles" / "ckpt" / f"head{k}"
        out = seed_dir / "ensembles" / "S" / f"{name}.npz"
        if episodes is None and not (ckpt / "config.json").exists():  # read the demos once
            from athena_ros.episodes import load_episodes
            from athena_ros.episodes.facts import KIND_DEMO
            from athena_ros.policy.checkpoint import read_spec

            episodes, _ = load_episodes(seed_dir / "data", kind=KIND_DEMO, spec=read_spec(base))
        _train(seed_dir / "data", ckpt, train_s, seed_of(seed_dir) + HEAD_SEED_OFFSET + k, 1,
               episodes)
        if not out.exists():
            root = seed_dir / "ensembles" / "features" / name
            featurized_s(seed_dir, hs, ckpt, 0, root, out)
            shutil.rmtree(root, ignore_errors=True)
        logger.info("ensembles %s: %s trained and scored", seed_dir, name)
        names.append(name)
    for model in ("full", "seed1") if full_last else ():  # over the same layers as a head's
        out = seed_dir / "ensembles" / "S" / f"{model}_last.npz"
        if (seed_dir / "ckpt" / model).exists() and not out.exists():
            root = seed_dir / "ensembles" / "features" / f"{model}_last"
            featurized_s(seed_dir, hs, seed_dir / "ckpt" / model, 0, root, out)
            shutil.rmtree(root, ignore_errors=True)
        if out.exists():
            names.append(f"{model}_last")
    return names


def _entry(path: Path) -> dict[str, Any]:
    with np.load(path) as z:
        out = {k: z[k] for k in z.files}
    out["meta"] = json.loads(str(out["meta"]))
    return out


def members(seed_dir: Path, heads: list[str]) -> dict[str, tuple[dict[str, Any], Path]]:
    """Member name -> (score matrix entry, checkpoint): full, seed1 (when scored), the heads."""
    out = {}
    for name in ("full", "seed1"):
        if (path := seed_dir / "S" / f"{name}_d0.npz").exists():
            out[name] = (_entry(path), seed_dir / "ckpt" / name)
    for name in heads:
        ckpt = seed_dir / "ckpt" / name.removesuffix("_last") if name.endswith("_last") else (
            seed_dir / "ensembles" / "ckpt" / name)
        out[name] = (_entry(seed_dir / "ensembles" / "S" / f"{name}.npz"), ckpt)
    return out


def options(names: list[str], heads: int) -> dict[str, list[str]]:
    """Option -> its members; the last one is exploratory (not under the rule)."""
    out = {REFERENCE: ["full"]}
    if "seed1" in names:
        out["2 full fine-tunes"] = ["full", "seed1"]
    hs = [f"head{k}" for k in range(heads)]
    if heads >= 1:
        out["one head"] = hs[:1]
    for k in sorted({2, heads}):
        if 2 <= k <= heads:
            out[f"{k} heads"] = hs[:k]
    if heads >= 1:
        out[f"full + {heads} heads (exploratory)"] = ["full", *hs]
    if "full_last" in names:
        out["full fine-tune, heads' layers only (exploratory)"] = ["full_last"]
    if "seed1_last" in names:
        out["2 full fine-tunes, heads' layers only (exploratory)"] = ["full_last", "seed1_last"]
    return out


def member_cost(entry: dict[str, Any], ckpt: Path) -> dict[str, float]:
    from athena_ros.policy.checkpoint import read_config

    return {"train_cpu": float(read_config(ckpt).get("train_cpu_seconds", float("nan"))),
            "influence_cpu": float(entry["meta"].get("cpu", float("nan")))}


def study(seed_dir: Path, heads: int, trainable: str = "last", steps: int | None = None,
          full_last: bool = False) -> dict[str, Any]:
    """One seed: the heads made, every option's AUC per kind and cost, the heads' Spearman."""
    from scipy.stats import spearmanr

    from athena_ros.influence.config import InfluenceConfig
    from athena_ros.influence.ensemble import ensemble_scores

    from .decompose_regime import _kinds
    from .decompose_scores import _episodes
    from .decompose_stats import rollout_set, scores

    s = json.loads((seed_dir.parent / "decompose_settings.json").read_text())
    if not s.get("init_path"):
        raise SystemExit(f"bench ensembles: {seed_dir.parent} was not fine-tuned from a base")
    mem = members(seed_dir, make_heads(seed_dir, s, heads, trainable, steps, full_last))
    full = mem["full"][0]
    demos, _ = _episodes(str(seed_dir / "data"))
    by_id = {d.episode_id: d for d in demos}
    eps = [by_id[str(i)] for i in full["demo_ids"]]
    facts = ([e.ground_truth.get("defect") for e in eps], [e.length for e in eps],
             [e.task for e in eps])
    harmful = tuple(s.get("harmful") or ("jitter",))
    mii = InfluenceConfig.from_yaml(s["influence"]).mii
    x: dict[str, np.ndarray] = {}
    for name, (entry, _) in mem.items():
        if list(entry["demo_ids"]) != list(full["demo_ids"]) or list(
                entry["rollout_ids"]) != list(full["rollout_ids"]):
            raise RuntimeError(f"{seed_dir} {name}: other episodes than the full fine-tune's")
        x[name] = scores(entry, rollout_set(entry["rollout_ids"], s["rollouts"], "A"),
                         "athena", mii)
    costs = {n: member_cost(e, c) for n, (e, c) in mem.items()}
    one = costs["full"]["train_cpu"] + costs["full"]["influence_cpu"]
    out: dict[str, Any] = {"seed_dir": str(seed_dir), "harmful": list(harmful),
                           "member_costs": costs, "options": {},
                           "member_scores": {n: v.tolist() for n, v in x.items()}}
    for opt, names in options(list(mem), heads).items():
        z = x[names[0]] if len(names) == 1 else ensemble_scores([x[n] for n in names], facts[2])
        total = sum(costs[n]["train_cpu"] + costs[n]["influence_cpu"] for n in names)
        out["options"][opt] = {"members": names, "auc": _kinds(z, facts, harmful),
                               "cpu": total, "vs_one": total / one, "scores": z.tolist()}
    hs = [n for n in x if n.startswith("head")]
    if "full_last" in x:
        out["spearman_full_full_last"] = float(spearmanr(x["full"], x["full_last"]).statistic)
        out["spearman_full_last_head0"] = float(spearmanr(x["full_last"], x["head0"]).statistic)
    if "seed1_last" in x:
        out["spearman_full_seed1_last"] = float(spearmanr(x["full_last"],
                                                          x["seed1_last"]).statistic)
    out["heads_alone_auc"] = [_kinds(x[n], facts, harmful)["all"] for n in hs]
    rho = {f"{a}-{b}": float(spearmanr(x[a], x[b]).statistic)
           for a, b in itertools.combinations(hs, 2)}
    out["spearman_heads"] = rho
    if "seed1" in x:
        out["spearman_full_seed1"] = float(spearmanr(x["full"], x["seed1"]).statistic)
        out["spearman_full_head0"] = float(spearmanr(x["full"], x["head0"]).statistic) if (
            hs) else None
    return out


def decide(results: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """The pre-registered rule per option: mean AUC (all kinds) >= the reference's + 0.02 and
    a worst seed no lower than the reference's worst."""
    def aucs(opt: str) -> list[float]:
        return [r["options"][opt]["auc"]["all"] for r in results]

    ref = aucs(REFERENCE)
    out = {}
    first = results[0]["options"]
    for opt in sorted(first, key=lambda o: (o != REFERENCE, "exploratory" in o, "head" in o,
                                             len(first[o].get("members", ())))):
        if not all(opt in r["options"] for r in results):
            continue
        a = aucs(opt)
        out[opt] = {"mean": float(np.mean(a)), "worst": float(min(a)), "per_seed": a,
                    "passes": bool(opt != REFERENCE and "exploratory" not in opt
                                   and np.mean(a) >= np.mean(ref) + 0.02 - 1e-12
                                   and min(a) >= min(ref) - 1e-12)}
    return out


def _f(x: Any) -> str:
    return "-" if x is None or x != x else f"{x:.2f}"


def _mean_worst(vals: list[float | None]) -> str:
    got = [v for v in vals if v is not None]
    if not got:
        return "-"
    return f"{np.mean(got):.2f} / {min(got):.2f} ({' / '.join(_f(v) for v in vals)})"


def markdown(results: list[dict[str, Any]]) -> str:
    """The options' table (AUC mean / worst and per seed, per kind, cost, the rule) and the
    heads' Spearman table."""
    from .common import markdown_table

    rule = decide(results)
    harmful = results[0]["harmful"]
    rows = []
    for opt, verdict in rule.items():
        per = [r["options"][opt] for r in results]
        n = len(per[0]["members"])
        cost = {k: np.mean([np.mean([r["member_costs"][m][k] for m in p["members"]])
                            for r, p in zip(results, per, strict=True)])
                for k in ("train_cpu", "influence_cpu")}
        rows.append([opt, str(n), _mean_worst([p["auc"]["all"] for p in per]),
                     *[_mean_worst([p["auc"].get(k) for p in per]).split(" (")[0]
                       for k in harmful],
                     f"{cost['train_cpu']:.0f}", f"{cost['influence_cpu']:.0f}",
                     f"{np.mean([p['cpu'] for p in per]):.0f}",
                     f"{np.mean([p['vs_one'] for p in per]):.2f}",
                     "reference" if opt == REFERENCE else "-" if "exploratory" in opt
                     else "passes" if verdict["passes"] else "fails"])
    text = markdown_table(
        ["option", "members", "AUC all: mean / worst (per seed)",
         *[f"{k}: mean / worst" for k in harmful], "train CPU s / member",
         "influence CPU s / member", "total CPU s", "x one policy", "rule"], rows)
    srows = []
    for r in results:
        rho = r["spearman_heads"]
        srows.append([Path(r["seed_dir"]).name, _f(rho.get("head0-head1")),
                      _f(np.mean(list(rho.values())) if rho else None),
                      _f(r.get("spearman_full_seed1")), _f(r.get("spearman_full_head0")),
                      " / ".join(_f(a) for a in r["heads_alone_auc"]),
                      _f(r.get("spearman_full_full_last")), _f(r.get("spearman_full_last_head0")),
                      _f(r.get("spearman_full_seed1_last"))])
    text += "\n\n" + markdown_table(
        ["seed", "Spearman head0 vs head1", "heads: mean over pairs", "full vs seed1",
         "full vs head0", "AUC all of each head alone", "full vs full on the heads' layers",
         "full on the heads' layers vs head0", "full vs seed1, both on the heads' layers"],
        srows)
    return text


def main(argv: list[str] | None = None) -> int:
    import torch

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("seed_dirs", nargs="*", type=Path)
    parser.add_argument("--merge", nargs="+", type=Path, default=[],
                        help="Results of earlier runs (their --out JSON, e.g. one per seed run "
                             "side by side): their seeds join the table; nothing recomputed.")
    parser.add_argument("--heads", type=int, default=4, help="K: heads per seed.")
    parser.add_argument("--trainable", default="last",
                        help="Comma-separated parameter patterns a head trains; 'last': the "
                             "base's last block and output layer.")
    parser.add_argument("--steps", type=int, default=None,
                        help="A head's training steps (default: the study's).")
    parser.add_argument("--full-last-layers", action="store_true",
                        help="Also score the full fine-tunes over the heads' layers only "
                             "(a diagnostic: the layers or the heads' training).")
    parser.add_argument("--out", default="build/bench/ensembles.json")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: "
                        "%(message)s", datefmt="%H:%M:%S")
    torch.set_num_threads(1)
    results = [r for path in args.merge for r in json.loads(path.read_text())["results"]]
    results += [study(d, args.heads, args.trainable, args.steps, args.full_last_layers)
                for d in args.seed_dirs]
    if not results:
        parser.error("name seed directories or --merge results")
    from .common import command_line, header, write_json

    write_json(args.out, {**header(command_line()), "results": results,
                          "decision": decide(results)})
    print(markdown(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
