"""Measurements of the ACT-style plug-in (RESULTS.md, "An ACT-style policy"):

* ``cost``: the shipped projection's featurization time against one forward + backward of the
  training loss on the same batch (CPU, one thread), and its coverage;
* ``signal``: the signal study for the ACT-style policy: demos recorded from a defect mix,
  ACT trained on all of them, its own rollouts (``eval --adapter``), ATHENA's scores
  (``curate --adapter``, shipped config) and the harmful-demo ROC-AUC against the simulator's
  ground truth (``athena_ros.bench.signal.ranking_quality``).

``python -m tests.plugins.act_study cost`` / ``python -m tests.plugins.act_study signal WORK``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from tests.plugins import act_policy

ACT = "tests.plugins.act_policy:make_adapter"


def cost(batch: int = 64, repeats: int = 5, seed: int = 0, k: int | None = None) -> dict:
    """Seconds per batch: featurization (shipped projection; ``k``: k_in = k_out instead) and
    forward + backward, timed interleaved, median of ``repeats``."""
    import dataclasses
    import os
    from types import SimpleNamespace

    from athena_ros.influence.config import InfluenceConfig
    from athena_ros.influence.featurize import KroneckerFeaturizer

    torch.set_num_threads(1)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    qpos = np.cumsum(rng.normal(scale=0.05, size=(batch, 14)), axis=0)
    ep = SimpleNamespace(episode_id="e", length=batch, qpos=qpos, qvel=np.gradient(qpos, axis=0),
                         actions=np.roll(qpos, -1, axis=0))
    stats = {f"{k}_{s}": [0.0 if s == "mean" else 1.0] * 14
             for k in ("qpos", "qvel", "act") for s in ("mean", "std")}
    adapter = act_policy.ACTAdapter(act_policy.ACTPolicy().eval(), {"stats": stats})
    samples = adapter.episode_samples(ep)
    cfg = InfluenceConfig.shipped()
    if k:
        cfg = dataclasses.replace(cfg, projection=dataclasses.replace(cfg.projection, k_in=k,
                                                                      k_out=k))
    feat = KroneckerFeaturizer(adapter.model, cfg.projection)
    feat.check(adapter, samples[:4], cfg.featurize.num_draws, cfg.featurize.seed)
    empty = torch.zeros(batch, 0)

    def fwd_bwd() -> None:
        adapter.model.zero_grad()
        adapter.training_loss(adapter.collate(samples), empty, empty).sum().backward()

    def featurize() -> None:
        feat.features(adapter, samples, "training_loss", cfg.featurize.num_draws, 0)

    runs: dict[str, list[float]] = {"forward_backward": [], "featurize": []}
    fwd_bwd(), featurize()  # warm-up
    for _ in range(repeats):  # interleaved
        for name, fn in (("forward_backward", fwd_bwd), ("featurize", featurize)):
            t = time.perf_counter()
            fn()
            runs[name].append(time.perf_counter() - t)
    times = {name: statistics.median(r) for name, r in runs.items()}
    return {"batch": batch, "k": cfg.projection.k_in, "load_avg_1min": os.getloadavg()[0],
            "parameters": feat.report["total"],
            "coverage": feat.report["share"], "layers": len(feat.layers),
            "feature_dim": feat.feature_dim, "seconds": times,
            "ratio": times["featurize"] / times["forward_backward"]}


def signal(work: Path, tasks: Sequence[str], demos: int, steps: int, rollouts: int,
           mix: str, seed: int = 0, pose: bool = False, ours: bool = False) -> dict:
    """The signal study of the ACT-style policy (``ours``: of our flow-matching policy, preset
    small, batch 32, the same steps) on a pool recorded from ``mix``."""
    from athena_ros.bench.quality_defs import HARMFUL
    from athena_ros.bench.signal import ranking_quality
    from athena_ros.cli import main as cli
    from athena_ros.episodes import load_episodes

    bags, ckpt = work / "bags" / "pool", work / ("ours_ckpt" if ours else "act_ckpt")
    plugin = [] if ours else ["--adapter", ACT]
    if not bags.exists():
        assert cli(["record-sim", "--tasks", *tasks, "--episodes", str(demos), "--mix", mix,
                    "--seed", str(seed), "--out", str(bags)]) == 0
    pool, _ = load_episodes(bags, kind="demo")
    if ours and not ckpt.is_dir():
        assert cli(["train", "--bags", str(bags), "--out", str(ckpt), "--init", "scratch",
                    "--preset", "small", "--steps", str(steps), "--batch-size", "32",
                    "--seed", str(seed), "--no-progress"]) == 0
    elif not ours and not (ckpt / act_policy.CONFIG).is_file():
        act_policy.train(pool, ckpt, steps=steps, seed=seed, pose=pose)
    if not load_episodes(bags, kind="rollout")[0]:
        assert cli(["eval", "--checkpoint", str(ckpt), *plugin, "--tasks", *tasks,
                    "--episodes", str(rollouts), "--workers", "1", "--save-rollouts",
                    str(bags), "--no-progress", "--json", str(work / "eval.json")]) == 0
    out = work / "athena.json"
    assert cli(["curate", "--bags", str(bags), "--checkpoint", str(ckpt), *plugin,
                "--method", "athena", "--ratio", "0.1", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    truth = {e.episode_id: (e.ground_truth.get("defect", "clean"), e.length, e.task)
             for e in pool}
    ids = [d["episode_id"] for d in result["demos"]]
    quality = ranking_quality([d["score"] for d in result["demos"]],
                              [truth[i][0] for i in ids], [truth[i][1] for i in ids],
                              [truth[i][2] for i in ids], HARMFUL)
    rollout = json.loads((work / "eval.json").read_text())
    return {"demos": len(ids), "harmful": sum(truth[i][0] in HARMFUL for i in ids),
            "harmful_kinds": list(HARMFUL), "rollout_success": rollout["mean_success"],
            "coverage": result["coverage"]["share"], **quality}


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    sub = parser.add_subparsers(dest="what", required=True)
    c = sub.add_parser("cost")
    c.add_argument("--batch", type=int, default=64)
    c.add_argument("--k", type=int, default=None, help="k_in = k_out (default: the shipped)")
    c.add_argument("--repeats", type=int, default=9)
    s = sub.add_parser("signal")
    s.add_argument("work", type=Path)
    s.add_argument("--tasks", nargs="+", default=["lift_right", "lift_left"])
    s.add_argument("--demos", type=int, default=40, help="demos per task")
    s.add_argument("--steps", type=int, default=3000, help="ACT training steps")
    s.add_argument("--rollouts", type=int, default=10, help="rollouts per task")
    s.add_argument("--mix", default="config/sim_tasks_harmful.yaml")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--pose", action="store_true",
                   help="ACT also observes the object pose (as our state policy does)")
    s.add_argument("--ours", action="store_true", help="our policy instead of ACT")
    args = parser.parse_args(argv)
    if args.what == "cost":
        out = cost(args.batch, args.repeats, k=args.k)
    else:
        out = signal(args.work, args.tasks, args.demos, args.steps, args.rollouts, args.mix,
                     args.seed, args.pose, args.ours)
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
