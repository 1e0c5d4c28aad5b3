"""``athena-ros bench speed --peers kronfluence``: the cost against the peer a user would pick
(issue 34 item 6), on the same policy, demos, rollouts and (tau, eps) draws.

Rollouts of ``bench speed``'s checkpoint (``evaluate``, seeds from ``ROLLOUT_SEED``) are the
queries; their return is +1 for a success and -1 for a failure. ATHENA's leg is what
``compute_influence`` does (featurization of the demos' training loss and the rollouts' own
loss, Eq. 5; the RTA fit, Eq. 6; ``S[j, i]``), timed per stage, in memory (no feature store).
Kronfluence's legs (:mod:`.peers_kronfluence`) fit each strategy's factors (EK-FAC, K-FAC,
diagonal, identity) on the same training samples and compute the pairwise scores of the
rollouts against them; a demo's S is the sum of its samples' scores. Each leg runs in its own
process with the same thread count, ``repeats`` times (medians reported). The per-demo scores
(local, cross, MII of Prop. 4.1; Global, Eq. 2) of both come from the same ``demo_scores``, so
their Spearman compares the curvature steps alone; ATHENA's identity (its projected gradients'
dot products) against Kronfluence's (the full gradients') checks the data and loss.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from . import common

logger = logging.getLogger(__name__)

HEADING = "Cost against Kronfluence (issue 34 item 6)"
MODULE = "athena_ros.bench.peers"
PEERS = ("kronfluence",)
ROLLOUT_SEED = 50_000  # far from the demos' seeds (sim.dataset.DEMO_SEED_BASE)
SCORES = ("local", "cross", "mii", "global")


def record_rollouts(ckpt: Path, tasks: list[str], per_task: int, out: Path) -> dict[str, int]:
    """``per_task`` rollouts of ``ckpt`` per task into ``out`` (once); episode id -> return."""
    from athena_ros.policy.evaluate import evaluate

    marker = out / "returns.json"
    if not marker.exists():
        result = evaluate(ckpt, tasks, per_task, seed=ROLLOUT_SEED, workers=1,
                          save_rollouts=out, progress=False)
        returns = {f"rollout-{t}-{i:04d}": -1 if ROLLOUT_SEED + i in r["failed_seeds"] else 1
                   for t, r in result["tasks"].items() for i in range(r["episodes"])}
        marker.write_text(json.dumps(returns, indent=1, sort_keys=True) + "\n")
    return json.loads(marker.read_text())


def run_leg(spec: dict[str, Any], strategies: list[str], rollouts: int, repeats: int
            ) -> dict[str, Any]:
    """Record the rollouts, run ATHENA's leg and one Kronfluence leg per strategy (fresh
    processes), and summarize times, ratios and Spearman figures."""
    from .peers_kronfluence import require_kronfluence

    require_kronfluence()  # before any rollout: a clear error when the extra is missing
    work = Path(spec["work"])
    rdir = work / f"rollouts_{Path(spec['ckpt']).name}_{rollouts}"
    returns = record_rollouts(Path(spec["ckpt"]), spec["tasks"], rollouts, rdir)
    spec = {**spec, "rollouts": str(rdir), "returns": returns, "repeats": repeats}
    legs = {"athena": common.run_worker(MODULE, {**spec, "leg": "athena"})}
    for strategy in strategies:
        logger.info("Kronfluence %s", strategy)
        legs[strategy] = common.run_worker(MODULE, {
            **spec, "leg": "kronfluence", "strategy": strategy,
            "factors": str(work / "kronfluence")})
    return summarize(legs, strategies)


def from_speed(args: argparse.Namespace, s: dict[str, Any], tasks: list[str], data: Path,
           ckpt: Path) -> None:
    """``bench speed --peers``: the leg at the largest K; its own JSON and RESULTS.md section."""
    from .peers_kronfluence import STRATEGIES

    strategies = args.peer_strategies or list(STRATEGIES)
    spec = {**s, "tasks": tasks, "data": str(data), "ckpt": str(ckpt)}
    out = str(Path(args.out).with_name(Path(args.out).stem + "_peers.json"))
    summary = run_leg(spec, strategies, args.peer_rollouts, args.repeats)
    payload = {**common.header(common.command_line()), "out": out, "repeats": args.repeats,
               "settings": {**s, "peer_tasks": tasks, "peer_rollouts": args.peer_rollouts,
                            "peer_strategies": strategies}, "summary": summary}
    common.write_json(out, payload)
    if args.results:
        common.update_section(args.results, HEADING, markdown(payload))


def _median(xs: list[float]) -> float:
    return float(statistics.median(xs))


def _demo_scores(s: np.ndarray, meta: dict[str, Any], mii_cfg: Any) -> dict[str, np.ndarray]:
    from athena_ros.influence.mii import demo_scores, effective_weighting
    from athena_ros.influence.score import performance_influence

    returns, lengths = np.asarray(meta["returns"], float), np.asarray(meta["lengths"], float)
    d = demo_scores(s, returns, lengths, meta["demo_tasks"], meta["rollout_tasks"], mii_cfg)
    glob = performance_influence(s, returns, lengths, effective_weighting(mii_cfg.returns,
                                                                          returns))
    return {"local": d.local, "cross": d.cross, "mii": d.score, "global": glob}


def _spearman(a: np.ndarray, b: np.ndarray) -> float | None:
    import scipy.stats

    if a is None or b is None or np.ptp(a) == 0 or np.ptp(b) == 0:
        return None
    return float(scipy.stats.spearmanr(a, b).statistic)


def summarize(legs: dict[str, dict[str, Any]], strategies: list[str]) -> dict[str, Any]:
    from athena_ros.influence.config import MIIConfig

    a = legs["athena"]
    meta = a["meta"]
    mii_cfg = MIIConfig(**meta["mii"])
    athena_s = {k: _median(a[k]) for k in ("featurize_s", "fit_s", "score_s")}
    athena_total = _median([sum(x) for x in zip(a["featurize_s"], a["fit_s"], a["score_s"],
                                                strict=True)])
    ours = {"rta": _demo_scores(np.asarray(a["s"]), meta, mii_cfg),
            "identity": _demo_scores(np.asarray(a["s_identity"]), meta, mii_cfg)}
    rows = []
    for strategy in strategies:
        k = legs[strategy]
        theirs = _demo_scores(np.asarray(k["s"]), meta, mii_cfg)
        total = _median([f + s for f, s in zip(k["fit_s"], k["score_s"], strict=True)])
        rows.append({
            "strategy": strategy, "fit_s": _median(k["fit_s"]),
            "score_s": _median(k["score_s"]), "total_s": total,
            "ratio_to_athena": total / athena_total, "runs_fit_s": k["fit_s"],
            "runs_score_s": k["score_s"], "loadavg_1min": k["loadavg_1min"],
            "peak_rss_mb": k["peak_rss_mb"],
            "spearman_vs_athena_rta": {n: _spearman(theirs[n], ours["rta"][n]) for n in SCORES},
            "spearman_vs_athena_identity": {n: _spearman(theirs[n], ours["identity"][n])
                                            for n in SCORES},
            "spearman_s_entries_vs_athena_rta": _spearman(np.ravel(k["s"]), np.ravel(a["s"])),
            "spearman_s_entries_vs_athena_identity": _spearman(np.ravel(k["s"]),
                                                               np.ravel(a["s_identity"])),
            "s": k["s"],
        })
    return {"meta": {k: v for k, v in meta.items() if k not in ("demo_tasks", "rollout_tasks",
                                                               "lengths", "returns")},
            "rollouts": len(meta["returns"]), "successes": int(sum(r > 0 for r in
                                                                   meta["returns"])),
            "athena": {**athena_s, "total_s": athena_total, "runs_featurize_s": a["featurize_s"],
                       "runs_fit_s": a["fit_s"], "runs_score_s": a["score_s"],
                       "loadavg_1min": a["loadavg_1min"], "peak_rss_mb": a["peak_rss_mb"],
                       "s": a["s"], "s_identity": a["s_identity"]},
            "spearman_athena_identity_vs_rta": {n: _spearman(ours["identity"][n],
                                                             ours["rta"][n]) for n in SCORES},
            "kronfluence": rows}


def _rho(x: float | None) -> str:
    return "n/a" if x is None else f"{x:+.2f}"


def markdown(p: dict[str, Any]) -> str:
    """The RESULTS.md section of a ``--peers kronfluence`` run."""
    s, summ = p["settings"], p["summary"]
    m, a = summ["meta"], summ["athena"]
    rows = [["ATHENA (featurize + RTA fit + S)",
             f"{a['featurize_s']:.2f} + {a['fit_s']:.2f}", f"{a['score_s']:.3f}",
             f"{a['total_s']:.2f}", "1", "", "", f"{a['loadavg_1min']:.1f}"]]
    for r in summ["kronfluence"]:
        rho, rid = r["spearman_vs_athena_rta"], r["spearman_vs_athena_identity"]
        rows.append([f"Kronfluence {r['strategy']}", f"{r['fit_s']:.2f}", f"{r['score_s']:.2f}",
                     f"{r['total_s']:.2f}", f"**{r['ratio_to_athena']:.1f}x**",
                     " / ".join(_rho(rho[n]) for n in SCORES),
                     " / ".join(_rho(rid[n]) for n in SCORES), f"{r['loadavg_1min']:.1f}"])
    table = common.markdown_table(
        ["leg", "fit s (ATHENA: featurize + fit)", "score s", "total s (median)",
         "x ATHENA", "Spearman vs ATHENA RTA: local / cross / MII / Global",
         "vs ATHENA identity", "load avg (1 min, end)"], rows)
    ident = summ["spearman_athena_identity_vs_rta"]
    return (
        f"Command: `{p['command']}`  \nMachine: {p['machine']}  \nDate: {p['date']}\n\n"
        f"Policy preset `{s['preset']}` ({m['params'] / 1e6:.2f}M parameters, trained "
        f"{s['train_steps']} steps), {m['demos']} demos of {len(s['peer_tasks'])} tasks "
        f"(N = {m['N']} samples), {summ['rollouts']} rollouts of that policy as queries "
        f"({m['rollout_samples']} samples, {summ['successes']} successes), M = {m['draws']} "
        f"draws per sample fixed by sample id for both; ATHENA P = {m['P']}, {m['hessian']} "
        f"rank {m['rank']}. Kronfluence 1.0.1: empirical Fisher, damping 0.1 x mean "
        f"eigenvalue, train batch = ATHENA's featurize batch, all rollouts in one query "
        f"batch. Each leg in its own process, {s['threads']} torch thread(s), "
        f"{p['repeats']} repeats (medians; every run in the JSON `{p['out']}`), niced, "
        f"on 2 cores shared with the other jobs running (load averages listed).\n\n"
        f"{table}\n\n"
        f"Per-demo scores from the same `demo_scores` (config `{s['influence']}`). ATHENA's "
        f"identity (projected dot products) against its RTA: "
        + " / ".join(_rho(ident[n]) for n in SCORES) + ".\n"
    )


# --- workers (each in its own process) ------------------------------------------------------


def _load(spec: dict[str, Any]):
    """``bench speed``'s influence config (k override), checkpoint and demos of the tasks,
    the rollouts, their samples and the scores' labels."""
    from athena_ros.episodes import load_episodes
    from athena_ros.episodes.facts import KIND_DEMO, KIND_ROLLOUT
    from athena_ros.influence.config import InfluenceConfig
    from athena_ros.policy.adapter import FlowMatchingAdapter

    cfg = InfluenceConfig.from_yaml(spec["influence"])
    if spec["k"]:
        cfg = dataclasses.replace(cfg, projection=dataclasses.replace(
            cfg.projection, k_in=spec["k"], k_out=spec["k"]))
    adapter = FlowMatchingAdapter.from_checkpoint(spec["ckpt"])
    demos, _ = load_episodes(spec["data"], kind=KIND_DEMO)
    demos = sorted((e for e in demos if e.task in spec["tasks"]), key=lambda e: e.episode_id)
    rollouts, _ = load_episodes(spec["rollouts"], kind=KIND_ROLLOUT)
    rollouts = sorted(rollouts, key=lambda e: e.episode_id)
    per_demo = [adapter.episode_samples(e) for e in demos]
    per_rollout = [adapter.episode_samples(e) for e in rollouts]
    meta = {"demos": len(demos), "N": sum(map(len, per_demo)),
            "rollout_samples": sum(map(len, per_rollout)),
            "demo_tasks": [e.task for e in demos], "rollout_tasks": [e.task for e in rollouts],
            "lengths": [len(s) for s in per_demo],
            "returns": [spec["returns"][e.episode_id] for e in rollouts],
            "draws": cfg.featurize.num_draws, "mii": dataclasses.asdict(cfg.mii),
            "params": sum(p.numel() for p in adapter.model.parameters())}
    return cfg, adapter, per_demo, per_rollout, meta


def _row_blocks(g: np.ndarray, rows: int):
    """BlockSource over an in-memory G, ``rows`` rows per block."""
    return lambda: (g[i: i + rows] for i in range(0, len(g), rows))


def _athena(spec: dict[str, Any]) -> dict[str, Any]:
    from athena_ros.influence.featurize import KroneckerFeaturizer
    from athena_ros.influence.rta import fit_hessian

    cfg, adapter, per_demo, per_rollout, meta = _load(spec)
    f = cfg.featurize
    feat = KroneckerFeaturizer(adapter.model, cfg.projection)
    feat.features(adapter, per_demo[0][:2], "training_loss", f.num_draws, f.seed)  # warm-up

    def featurize(episodes):
        rows = [feat.features(adapter, s[i: i + f.batch_size], "training_loss", f.num_draws,
                              f.seed).detach().numpy() for s in episodes
                for i in range(0, len(s), f.batch_size)]
        bounds = np.cumsum([0, *map(len, episodes)])
        g = np.concatenate(rows).astype(np.float32)
        return g, np.stack([g[lo:hi].sum(0, dtype=np.float64)
                            for lo, hi in zip(bounds[:-1], bounds[1:], strict=True)])

    out: dict[str, list[float]] = {"featurize_s": [], "fit_s": [], "score_s": []}
    for _ in range(spec["repeats"]):
        t0 = time.perf_counter()
        g, phi_tr = featurize(per_demo)
        _, phi_te = featurize(per_rollout)  # rollout_loss: the rollouts' own training loss
        t1 = time.perf_counter()
        hessian = fit_hessian(_row_blocks(g, cfg.store.block_rows), cfg.hessian)
        t2 = time.perf_counter()
        s = hessian.score(phi_te, phi_tr)
        t3 = time.perf_counter()
        for key, dt in zip(out, (t1 - t0, t2 - t1, t3 - t2), strict=True):
            out[key].append(dt)
    meta.update(P=feat.feature_dim, rank=cfg.hessian.rank, hessian=cfg.hessian.method)
    return {**out, "s": np.asarray(s).tolist(), "s_identity": (phi_te @ phi_tr.T).tolist(),
            "meta": meta}


def _kronfluence(spec: dict[str, Any]) -> dict[str, Any]:
    import copy

    from . import peers_kronfluence as pk

    cfg, adapter, per_demo, per_rollout, meta = _load(spec)
    f = cfg.featurize
    train, owner = pk.train_items(adapter, per_demo, f.num_draws, f.seed)
    queries = pk.rollout_items(adapter, per_rollout, f.num_draws, f.seed)
    out = pk.kronfluence_scores(copy.deepcopy(adapter.model), train, owner, queries,
                                spec["strategy"], Path(spec["factors"]), f.batch_size,
                                spec["repeats"])
    return {"fit_s": out["fit_s"], "score_s": out["score_s"], "s": out["s"].tolist()}


def _worker(spec: dict[str, Any]) -> dict[str, Any]:
    import torch

    logging.disable(logging.WARNING)
    torch.set_num_threads(spec["threads"])
    out = _athena(spec) if spec["leg"] == "athena" else _kronfluence(spec)
    out.update(peak_rss_mb=common.peak_rss_kb() / 1024, loadavg_1min=os.getloadavg()[0],
               threads=torch.get_num_threads())
    return out


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--worker":
        print(json.dumps(_worker(json.loads(sys.argv[2]))))
