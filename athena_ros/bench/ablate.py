"""Influence ablations for the signal study (``bench quality --ablations``): ATHENA's ranking
under each documented option of ``config/influence.yaml``, scored against the ground truth on
the seeds already prepared in the work directory (features are reused where their key allows).
"""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path
from typing import Any

from .quality_defs import harmful_of
from .signal import kind_quality, ranking_quality

logger = logging.getLogger(__name__)

#: name -> (section -> field overrides, fraction of each task's curation rollouts used)
VARIANTS: dict[str, tuple[dict[str, dict[str, Any]], float]] = {
    "as_given": ({}, 1.0),  # the config of --influence
    "balanced": ({"mii": {"returns": "balanced"}}, 1.0),
    "success_returns": ({"mii": {"returns": "success"}}, 1.0),  # R = 1 / 0, mean over successes
    "paper_returns": ({"mii": {"returns": "paper"}}, 1.0),  # R = +-1 over all rollouts (Eq. 2)
    "rollout_loss": ({"featurize": {"test_quantity": "rollout_loss"}}, 1.0),
    # the paper's exact form: square-flow surrogate with Eq. app_action_inf_sf's sign, R = +-1
    "square_flow": ({"featurize": {"test_quantity": "square_flow"}, "mii": {"returns": "paper"}},
                    1.0),
    "balanced_rollout_loss": ({"mii": {"returns": "balanced"},
                               "featurize": {"test_quantity": "rollout_loss"}}, 1.0),
    "rank32": ({"hessian": {"rank": 32}}, 1.0),  # RTA rank r = 32
    "draws8": ({"featurize": {"num_draws": 8}}, 1.0),  # M = 8 (tau, eps) draws per sample
    "damping_x10": ({"hessian": {"damping_scale": 1.0}}, 1.0),
    "half_rollouts": ({}, 0.5),  # half of each task's curation rollouts
    # the curation policy's last 3 checkpoints, 500 steps apart, standardized and averaged
    "checkpoints3": ({"ensemble": {"checkpoints": 3}}, 1.0),
    # with other policies on the same demos (training seeds + 1, + 2), trained on first use
    "seeds2": ({"ensemble": {"policies": ["<seed + 1>"]}}, 1.0),
    "seeds3": ({"ensemble": {"policies": ["<seed + 1>", "<seed + 2>"]}}, 1.0),
    # two stages: a policy trained on the screened ranking's kept demos, and its own rollouts,
    # score every demo (a stronger policy wins more rollouts to learn the contrast from)
    "screened_policy": ({}, 1.0),
}
#: The seed-ensemble variants: name -> policies in the ensemble.
SEED_ENSEMBLES = {"seeds2": 2, "seeds3": 3}


def _config(base: Any, overrides: dict[str, dict[str, Any]]) -> Any:
    return dataclasses.replace(base, **{
        section: dataclasses.replace(getattr(base, section), **fields)
        for section, fields in overrides.items()})


def methods_of(s: dict[str, Any]) -> tuple[str, ...]:
    """The rankings an ablation scores: ATHENA, and the screened ranking when the run has it
    (the options change its ATHENA half)."""
    return ("athena",) + (("athena_outlier",) if "athena_outlier" in s["methods"] else ())


def run(work: Path, s: dict[str, Any], names: list[str] | None = None,
        methods: tuple[str, ...] = ("athena",)) -> dict[str, Any]:
    """Per variant (``names``, default all) and method: ranking quality per prepared seed.
    One torch thread, as the benchmark's jobs: two threads on two busy cores are slower."""
    import torch

    from athena_ros.curation.job import curate
    from athena_ros.episodes import load_episodes
    from athena_ros.episodes.facts import KIND_ROLLOUT, LABEL_SUCCESS
    from athena_ros.influence.config import InfluenceConfig

    torch.set_num_threads(1)
    out: dict[str, Any] = {}
    for seed in s["seeds"]:
        seed_dir = work / f"seed{seed}"
        if not (seed_dir / "demos.json").exists():
            continue
        info = json.loads((seed_dir / "demos.json").read_text())
        base = InfluenceConfig.from_yaml(s["influence"])
        features = str((seed_dir / "features").resolve())
        base = dataclasses.replace(
            base, store=dataclasses.replace(base.store, root=features),
            curation=dataclasses.replace(base.curation, seed=seed))
        episodes, bad = load_episodes(seed_dir / "data")
        for name in names or list(VARIANTS):
            overrides, fraction = VARIANTS[name]
            if name in SEED_ENSEMBLES:
                from .quality_jobs import seed_twins

                twins = seed_twins(seed_dir, s, seed, SEED_ENSEMBLES[name])
                overrides = {"ensemble": {"policies": [str(t.resolve()) for t in twins]}}
            checkpoint, pool = seed_dir / "ckpt" / "full", episodes
            if name == "screened_policy":
                from athena_ros.episodes.facts import KIND_DEMO

                from .quality_jobs import screened_policy

                checkpoint, rollouts = screened_policy(seed_dir, s, seed)
                pool = [e for e in episodes if e.kind == KIND_DEMO] + load_episodes(rollouts)[0]
            per_task = max(2, int(s["rollouts"] * fraction))  # rollout-<task>-<index>
            eps = [e for e in pool if e.kind != KIND_ROLLOUT
                   or int(e.episode_id.rsplit("-", 1)[1]) < per_task]
            for method in methods:
                outcome = curate(seed_dir / "data", method, 0.5, checkpoint,
                                 _config(base, overrides), loaded=(eps, bad))
                ids = [d.episode_id for d in outcome.demos]
                facts = ([d.score for d in outcome.demos], [info[i]["defect"] for i in ids],
                         [info[i]["length"] for i in ids], [info[i]["task"] for i in ids])
                row = ranking_quality(*facts, harmful_of(s))
                if len(harmful_of(s)) > 1:
                    row.update({f"auc_strata/{k}": v
                                for k, v in kind_quality(*facts, harmful_of(s)).items()})
                removed = [d.episode_id for d in outcome.demos if not d.kept]
                row["precision_0.5"] = (sum(info[i]["defect"] in harmful_of(s) for i in removed)
                                        / max(1, len(removed)))
                row["rollouts"] = outcome.rollouts_used
                row["rollout_success"] = (sum(r["label"] == LABEL_SUCCESS for r in outcome.rollouts)
                                          / max(1, len(outcome.rollouts)))
                out.setdefault(name, {}).setdefault(method, {})[str(seed)] = row
                logger.info("ablation %s / %s seed %d: %s", name, method, seed, row)
    return out


def record(path: Path, new: dict[str, Any]) -> dict[str, Any]:
    """Merge ``new`` rows (variant -> method -> seed -> row) into the table at ``path`` and
    return it: a later run on other seeds or variants adds its rows, and replaces only the
    rows it computed again. Under a lock, so runs on different seeds may end together."""
    from athena_ros.atomic import locked, write_atomic

    with locked(path.with_name(f".{path.name}.lock")):
        table = json.loads(path.read_text()) if path.exists() else {}
        for variant, methods in new.items():
            for method, seeds in methods.items():
                table.setdefault(variant, {}).setdefault(method, {}).update(seeds)
        write_atomic(path, json.dumps(table, indent=1) + "\n")
    return table


def markdown(ablations: dict[str, Any]) -> str:
    from .common import markdown_table

    def mean(rows: dict[str, Any], key: str) -> str:
        vals = [r[key] for r in rows.values() if r.get(key) is not None]
        return f"{sum(vals) / len(vals):.2f}" if vals else "-"

    def per_seed(rows: dict[str, Any], key: str) -> str:
        return " / ".join("-" if rows[k].get(key) is None else f"{rows[k][key]:.2f}"
                          for k in sorted(rows, key=int))

    def change(name: str) -> str:
        if name == "screened_policy":
            return "curation policy trained on the screened ranking's kept demos; its rollouts"
        overrides, fraction = VARIANTS.get(name, ({}, 1.0))
        parts = [f"{sec}.{k} = {v}" for sec, fields in overrides.items() for k, v in fields.items()]
        parts += [f"{fraction:g} of the rollouts"] if fraction != 1.0 else []
        return "; ".join(parts) or "none"

    kinds = sorted({k.split("/", 1)[1] for methods in ablations.values()
                    for seeds in methods.values() for r in seeds.values() for k in r
                    if k.startswith("auc_strata/")})
    rows = [[name, change(name), method, str(len(seeds)), mean(seeds, "auc"),
             mean(seeds, "auc_strata"), per_seed(seeds, "auc_strata"),
             *[mean(seeds, f"auc_strata/{k}") for k in kinds], mean(seeds, "auc_resid"),
             mean(seeds, "precision_0.5"), per_seed(seeds, "rollout_success")]
            for name, methods in ablations.items() for method, seeds in methods.items()]
    return markdown_table(["variant", "change", "method", "seeds", "harmful ROC-AUC",
                           "AUC within length strata", "per seed (strata)",
                           *[f"{k} only (strata)" for k in kinds],
                           "AUC, length regressed out", "precision @ rho=0.5",
                           "rollouts won per seed"], rows)
