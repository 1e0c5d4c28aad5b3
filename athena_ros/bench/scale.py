"""``athena-ros bench scale``: the influence pipeline as 1, 2, ... torchrun ranks, same data.

Synthetic episodes of (state, task, chunk) samples scored by a transformer action expert
(``athena_ros.policy.vla``, preset ``--preset``): featurization (Eq. 5) sharded by episode,
the RTA sketch (Eq. 6) all-reduced, S[j, i] and MII scores (Prop. 4.1) on every rank. Each
rank count runs under ``torchrun --standalone`` (gloo on CPU, nccl with ``--device cuda``)
into a fresh feature store, one torch thread per rank. Reported per rank count: wall time of
the launch, and rank 0's time of featurization and of the Hessian + scoring stage; the speedup
over 1 rank; and whether features (bitwise, per store file), S, scores and the kept set equal
the 1-rank run.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from . import common

logger = logging.getLogger(__name__)
HEADING = "Scale: torchrun ranks"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    common.add_common_arguments(parser, "scale")
    parser.add_argument("--ranks", type=int, nargs="+", default=[1, 2],
                        help="Rank counts to run (the first is the reference).")
    parser.add_argument("--preset", default="vla-small", help="policy.vla preset.")
    parser.add_argument("--demos", type=int, default=32, help="Demo episodes.")
    parser.add_argument("--rollouts", type=int, default=8, help="Rollout episodes.")
    parser.add_argument("--length", type=int, default=40, help="Samples per episode.")
    parser.add_argument("--k", type=int, default=8, help="k_in = k_out (P = layers * k^2).")
    parser.add_argument("--rank", type=int, default=64, help="RTA rank r.")
    parser.add_argument("--device", default="cpu", help="cpu | cuda (one GPU per rank).")
    parser.add_argument("--work-dir", default="build/bench/scale",
                        help="Feature stores of the runs (emptied first).")


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from athena_ros.influence.distributed import torchrun_command, torchrun_env

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.quick:
        args.preset, args.demos, args.rollouts, args.length, args.k, args.rank = (
            "vla-tiny", 6, 3, 5, 2, 8)
        args.work_dir = str(Path(args.out).parent / "scale_quick")
    work = Path(args.work_dir)
    shutil.rmtree(work, ignore_errors=True)
    spec = {k: getattr(args, k) for k in ("preset", "demos", "rollouts", "length", "k", "rank",
                                          "device")}
    runs: list[dict[str, Any]] = []
    for nproc in args.ranks:
        out = work / f"ranks{nproc}.json"
        job = {**spec, "root": str(work / f"store{nproc}"), "out": str(out)}
        cmd = torchrun_command(nproc, "athena_ros.bench.scale", ["--worker", json.dumps(job)])
        load = os.getloadavg()[0]
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, env=torchrun_env(), capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            raise RuntimeError(f"{nproc} ranks failed:\n{proc.stderr[-4000:]}")
        res = json.loads(out.read_text())
        res.update(nproc=nproc, wall_s=wall, loadavg_start=load,
                   loadavg_end=os.getloadavg()[0])
        runs.append(res)
        logger.info("%d rank(s): wall %.1f s, featurize %.1f s, hessian+scores %.1f s", nproc,
                    wall, res["featurize_s"], res["hessian_s"])
    ref = runs[0]
    ref_store = work / f"store{ref['nproc']}"
    for r in runs:
        store = work / f"store{r['nproc']}"
        files = sorted(p.relative_to(store) for p in store.rglob("*.npy"))
        ref_files = sorted(p.relative_to(ref_store) for p in ref_store.rglob("*.npy"))
        r["store_files"] = len(files)
        r["features_bitwise_equal"] = files == ref_files and all(
            np.array_equal(np.load(store / f), np.load(ref_store / f)) for f in files)
        s, s0 = np.asarray(r["s"]), np.asarray(ref["s"])
        r["s_max_rel_diff"] = float(np.abs(s - s0).max() / np.abs(s0).max())
        r["scores_equal"] = r["score"] == ref["score"]
        r["kept_equal"] = r["kept"] == ref["kept"]
        r["speedup_wall"] = ref["wall_s"] / r["wall_s"]
        r["speedup_featurize"] = ref["featurize_s"] / r["featurize_s"]
        r["speedup_hessian"] = ref["hessian_s"] / r["hessian_s"]
    payload = {**common.header(common.command_line()),
               "args": {k: v for k, v in vars(args).items() if not k.startswith("_")},
               "results": [{k: v for k, v in r.items() if k not in ("s", "score")}
                           for r in runs]}
    common.write_json(args.out, payload)
    if args.results:
        common.update_section(args.results, HEADING + (" (quick)" if args.quick else ""),
                              _markdown(payload))
    return 0


def _markdown(p: dict[str, Any]) -> str:
    a, rows = p["args"], p["results"]
    r0 = rows[0]
    table = common.markdown_table(
        ["ranks", "wall s (speedup)", "featurize s (speedup)", "Hessian + S + scores s",
         "features bitwise = 1 rank", "max rel. diff S", "scores / kept set = 1 rank",
         "load avg start / end"],
        [[r["nproc"], f"{r['wall_s']:.1f} ({r['speedup_wall']:.2f}x)",
          f"{r['featurize_s']:.1f} ({r['speedup_featurize']:.2f}x)",
          f"{r['hessian_s']:.2f} ({r['speedup_hessian']:.2f}x)",
          "yes" if r["features_bitwise_equal"] else "NO", f"{r['s_max_rel_diff']:.1e}",
          f"{'yes' if r['scores_equal'] else 'NO'} / {'yes' if r['kept_equal'] else 'NO'}",
          f"{r['loadavg_start']:.1f} / {r['loadavg_end']:.1f}"] for r in rows],
    )
    return (
        f"Command: `{p['command']}`  \nMachine: {p['machine']}  \nDate: {p['date']}\n\n"
        f"`athena_ros.policy.vla` preset `{a['preset']}` ({r0['params'] / 1e6:.1f}M parameters, "
        f"P = {r0['dim']}), {a['demos']} demos and {a['rollouts']} rollouts of {a['length']} "
        f"samples, 1 (tau, eps) draw per sample; RTA r = {a['rank']}, p = 16, q = 1, MII "
        f"scores, 25% of demos removed. Each rank count is one `torchrun --standalone "
        f"--nproc-per-node N` launch on {a['device']} "
        f"({'gloo' if a['device'] == 'cpu' else 'nccl'}), one torch thread per rank, into "
        f"an empty feature store. Wall = the whole launch (process start, torch import, model "
        f"build); featurize and Hessian + S + scores are rank 0's stage times. The 2 cores are "
        f"shared with other jobs (1-minute load average at start and end listed), so a speedup "
        f"below the rank count partly reflects that load.\n\n{table}\n"
    )


# --- worker (each torchrun rank) ------------------------------------------------------------


def _worker(spec: dict[str, Any]) -> None:
    import torch

    from athena_ros.curation.select import select
    from athena_ros.influence.config import (
        FeaturizeConfig,
        HessianConfig,
        InfluenceConfig,
        ProjectionConfig,
        RuntimeConfig,
        StoreConfig,
    )
    from athena_ros.influence.distributed import finish, init_distributed
    from athena_ros.influence.pipeline import compute_influence
    from athena_ros.policy.vla import VLA_PRESETS, VLAActionExpert, VLAAdapter, synthetic_samples

    torch.set_num_threads(1)
    logging.basicConfig(level=logging.WARNING)
    reducer, _ = init_distributed(spec["device"])
    torch.manual_seed(0)
    model = VLAActionExpert(VLA_PRESETS[spec["preset"]])
    adapter = VLAAdapter(model)

    def episodes(kind: str, count: int, seed: int) -> dict[str, list]:
        return {f"{kind}{i:04d}": synthetic_samples(model.config, spec["length"], seed + i,
                                                    f"{kind}{i:04d}") for i in range(count)}

    demos, rollouts = episodes("demo", spec["demos"], 0), episodes("ro", spec["rollouts"], 10**6)
    demo_tasks = {e: "AB"[i % 2] for i, e in enumerate(demos)}
    rollout_tasks = {e: "AB"[i % 2] for i, e in enumerate(rollouts)}
    returns = {e: (1 if i % 3 else -1) for i, e in enumerate(rollouts)}
    k = spec["k"]
    cfg = InfluenceConfig(
        projection=ProjectionConfig(k_in=k, k_out=k, layers=["blocks.*"]),
        featurize=FeaturizeConfig(num_draws=1, batch_size=spec["length"]),
        store=StoreConfig(root=spec["root"]),
        hessian=HessianConfig(rank=spec["rank"], oversampling=16, power_iters=1),
        runtime=RuntimeConfig(device=spec["device"]),
    )
    reducer.barrier()
    res = compute_influence(adapter, demos, rollouts, demo_tasks, rollout_tasks, returns, cfg,
                            checkpoint=f"bench-scale-{spec['preset']}", reducer=reducer)
    kept = select(res.demo_ids, res.scores.score, [demo_tasks[e] for e in res.demo_ids],
                  0.25).kept
    if reducer.rank == 0:
        Path(spec["out"]).write_text(json.dumps({
            "featurize_s": res.seconds["featurize"],
            "hessian_s": res.seconds["hessian_and_scores"],
            "params": sum(p.numel() for p in model.parameters()),
            "dim": int(res.hessian.v.shape[0]),
            "n_rows": int(res.hessian.n_rows), "world_size": reducer.world_size,
            "s": res.s.tolist(), "score": res.scores.score.tolist(), "kept": sorted(kept)}))
    finish()


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--worker":
        _worker(json.loads(sys.argv[2]))
