"""What the offline scorers see, per defect kind, without any policy:
``python -m athena_ros.bench.offline_scorers SEED...``.

For each seed: the scripted demos of a defect mix (default ``config/sim_tasks_harmful.yaml``,
3 tasks x 50; no bags, no training), the experts' own success per defect, and for each
offline scorer (jerk, SPARC, action outliers) and each harmful kind the signal study's ROC-AUC
(``bench.signal.ranking_quality``: raw and within length strata) of that kind's demos against
the benign ones (the other harmful kinds left out). 1 = the kind is removed first, 0.5 = chance,
below 0.5 = the scorer keeps it before the benign demos.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

import numpy as np

from athena_ros.bench.signal import ranking_quality
from athena_ros.curation import outlier, smoothness
from athena_ros.sim.dataset import generate, load_task_mix, plan_dataset

SCORERS = {"jerk": smoothness.jerk_scores, "sparc": smoothness.sparc_scores,
           "outlier": outlier.outlier_scores}


def study(seed: int, mix: str, tasks: list[str], demos: int,
          harmful: tuple[str, ...]) -> dict[str, Any]:
    """One seed's expert success per defect and AUC per (scorer, harmful kind | all)."""
    eps = list(generate(plan_dataset(tasks, demos, load_task_mix(mix), seed), path=mix))
    acts, task = [e.actions for e in eps], [e.task for e in eps]
    kinds, lengths = [e.defect for e in eps], [len(e) for e in eps]
    row: dict[str, Any] = {"expert_success": {
        k: float(np.mean([e.success for e in eps if e.defect == k])) for k in sorted(set(kinds))}}
    for name, score in SCORERS.items():
        s = score(acts, task)
        for names in [(k,) for k in harmful] + [harmful]:
            keep = [i for i, k in enumerate(kinds) if k in names or k not in harmful]
            row[f"{name}/{'+'.join(names)}"] = ranking_quality(
                s[keep], [kinds[i] for i in keep], [lengths[i] for i in keep],
                [task[i] for i in keep], names)
    return row


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("seeds", type=int, nargs="+")
    parser.add_argument("--mix", default="config/sim_tasks_harmful.yaml")
    parser.add_argument("--tasks", nargs="+", default=["lift_right", "lift_left",
                                                       "place_on_target"])
    parser.add_argument("--demos", type=int, default=50, help="demos per task")
    parser.add_argument("--harmful", nargs="+", default=["jitter", "blind", "drop"])
    parser.add_argument("--out", default="build/bench/offline_scorers.json")
    args = parser.parse_args(argv)
    out = {str(seed): study(seed, args.mix, args.tasks, args.demos, tuple(args.harmful))
           for seed in args.seeds}
    with open(args.out, "w") as fh:
        json.dump(out, fh, indent=1)
    keys = [k for k in out[str(args.seeds[0])] if k != "expert_success"]
    for key in keys:
        print(key, " | ".join(f"{r[key]['auc']:.2f} ({r[key]['auc_strata']:.2f})"
                              for r in out.values()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
