"""``athena-ros bench speed``: the paper's Table 1 at our scale, unaccelerated vs ATHENA.

The unaccelerated pipeline (Sec. 6.1, CUPID/TRAK style) forms explicit per-sample gradients
(``influence.dense``: torch.func vmap(grad)) and projects them with the dense
``Omega = P_in ⊗ P_out``, then inverts ``G^T G + lambda I`` densely (Cholesky, Eq. 3). ATHENA
projects layer-local factors (Eq. 5, ``KroneckerFeaturizer``) and fits the rank-r RTA (Eq. 6).
Both see the same policy (``athena_ros.policy``), the same simulated demos of K tasks (N samples
growing with K), the same (tau, eps) draws and the same projection, so their features agree.

Stages are timed separately (featurization of the N training samples; Hessian = fit plus
``S[j, i]`` over the demos' summed features) and together. Each (K, method, stage) runs in a
fresh process whose peak RSS is its own (``common.run_worker``). Dense featurization of all N
samples is infeasible: it is timed on the first ``--dense-samples`` samples and extrapolated
linearly per sample, and labeled so.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import sys
import time
from pathlib import Path
from typing import Any

from . import common, sections

logger = logging.getLogger(__name__)

HEADING = "Speed: ATHENA vs unaccelerated"
MODULE = "athena_ros.bench.speed"
ALL_TASKS = ("lift_right", "lift_left", "transfer_cube", "place_on_target")

#: Mode -> settings; explicit flags override them.
MODES: dict[str, dict[str, Any]] = {
    "full": {"task_counts": [1, 2, 4], "demos": 50, "preset": "small", "k": None,
             "dense_samples": 32, "dense_batch": 8},
    "quick": {"task_counts": [1, 2, 4], "demos": 4, "preset": "small", "k": None,
              "dense_samples": 16, "dense_batch": 8},
    "tiny": {"task_counts": [1, 2], "demos": 1, "preset": "tiny", "k": 8,
             "dense_samples": 4, "dense_batch": 2},
}
_FLAGS = ("task_counts", "demos", "preset", "k", "dense_samples", "dense_batch")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    common.add_common_arguments(parser, "speed")
    parser.add_argument("--tiny", action="store_true", help="Smoke-test configuration.")
    parser.add_argument("--work", default=None,
                        help="Work directory (demos, checkpoint, feature files). "
                             "Default build/bench/speed[_quick|_tiny].")
    parser.add_argument("--task-counts", type=int, nargs="+", default=None,
                        help="K values: the first K of the four tasks.")
    parser.add_argument("--demos", type=int, default=None, help="Demos per task.")
    parser.add_argument("--preset", default=None, help="Policy preset: tiny | small | large.")
    parser.add_argument("--k", type=int, default=None,
                        help="k_in = k_out of every projected layer (default: --influence).")
    parser.add_argument("--dense-samples", type=int, default=None,
                        help="Samples the dense featurization is timed on (then extrapolated).")
    parser.add_argument("--dense-batch", type=int, default=None,
                        help="Samples per vmap(grad) batch of the dense featurization.")
    parser.add_argument("--influence", default="config/influence.yaml",
                        help="Influence config: projection, draws M, RTA rank, damping.")
    parser.add_argument("--mix", default=None, help="Defect mix YAML of the recorded demos.")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch and BLAS threads of every measured process.")
    parser.add_argument("--train-steps", type=int, default=50,
                        help="Steps of the (timing-only) policy checkpoint; costs do not "
                             "depend on the weights.")
    parser.add_argument("--peers", nargs="+", choices=("kronfluence",), default=[],
                        help="Also time these peers beside ATHENA at the largest K, on the same "
                             "policy, samples and draws (bench.peers; the 'peers' extra).")
    parser.add_argument("--peers-only", action="store_true",
                        help="Run only the peer leg (no unaccelerated comparison).")
    parser.add_argument("--peer-strategies", nargs="+", default=None,
                        help="Kronfluence strategies (default: ekfac kfac diagonal identity).")
    parser.add_argument("--peer-rollouts", type=int, default=2,
                        help="Rollouts of the checkpoint per task: the peer leg's queries.")
    parser.add_argument("--repeats", type=int, default=3,
                        help="Timed repeats of each peer-leg process (medians).")


def _mode(args: argparse.Namespace) -> str:
    return "tiny" if args.tiny else "quick" if args.quick else "full"


def run(args: argparse.Namespace) -> int:
    from athena_ros.episodes import load_episodes
    from athena_ros.episodes.facts import KIND_DEMO
    from athena_ros.policy.config import PRESETS, PolicyConfig, TrainConfig
    from athena_ros.policy.train import train_policy
    from athena_ros.sim.dataset import default_config_path
    from athena_ros.sim.record import record_dataset

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: "
                        "%(message)s", datefmt="%H:%M:%S")
    mode = _mode(args)
    s = dict(MODES[mode])
    s.update({k: getattr(args, k) for k in _FLAGS if getattr(args, k) is not None})
    work = Path(args.work or f"build/bench/speed{'' if mode == 'full' else '_' + mode}")
    if args.out == "build/bench/speed.json" and mode != "full":
        args.out = f"build/bench/speed_{mode}.json"
    s.update(mode=mode, work=str(work), influence=str(args.influence), threads=args.threads,
             mix=os.path.relpath(args.mix or default_config_path()), train_steps=args.train_steps)
    tasks = list(ALL_TASKS[: max(s["task_counts"])])
    if args.peers:
        from .peers_kronfluence import require_kronfluence

        require_kronfluence()  # a clear error before anything is recorded or trained
    steps = "" if args.train_steps == 50 else f"_s{args.train_steps}"
    data, ckpt = work / "data", work / f"ckpt_{s['preset']}{steps}"
    record_dataset(data, tasks, s["demos"], s["mix"], seed=0)
    if not (ckpt / "config.json").exists():
        episodes, _ = load_episodes(data, kind=KIND_DEMO)
        train_policy(episodes, ckpt, PolicyConfig(**PRESETS[s["preset"]], tasks=tuple(tasks)),
                     TrainConfig(steps=args.train_steps, threads=args.threads), progress=False)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(args.threads)  # inherited by the measured processes
    if args.peers:
        from .peers import from_speed

        from_speed(args, s, tasks[: max(s["task_counts"])], data, ckpt)
        if args.peers_only:
            return 0
    rows: list[dict[str, Any]] = []
    summary: list[dict[str, Any]] = []
    for k in s["task_counts"]:
        spec = {**s, "tasks": tasks[:k], "data": str(data), "ckpt": str(ckpt),
                "g": str(work / f"G_K{k}.f32"), "sums": str(work / f"sums_K{k}.npy")}
        res = {}
        for method in ("athena_feat", "dense_feat", "athena_hess", "dense_hess"):
            logger.info("K=%d: %s", k, method)
            res[method] = common.run_worker(MODULE, {**spec, "method": method})
            res[method]["K"] = k
            rows.append(res[method])
        summary.append(_summarize(k, res))
        logger.info("K=%d: %s", k, json.dumps(summary[-1]))
        for key in ("g", "sums"):
            Path(spec[key]).unlink(missing_ok=True)
    payload = {**common.header(common.command_line()), "settings": s, "results": rows,
               "summary": summary}
    common.write_json(args.out, payload)
    if args.results:
        sections.update_mode_sections(
            args.results, HEADING, args.out,
            {"full": "build/bench/speed.json", "quick": "build/bench/speed_quick.json"},
            markdown, payload)
    return 0


def _summarize(k: int, r: dict[str, dict[str, Any]]) -> dict[str, Any]:
    af, df, ah, dh = (r[m] for m in ("athena_feat", "dense_feat", "athena_hess", "dense_hess"))
    dense_feat_s = df["time_per_sample_s"] * af["samples"]
    feat = {"athena_s": af["time_s"], "dense_s": dense_feat_s,
            "dense_extrapolated": df["samples"] < af["samples"],
            "dense_measured_samples": df["samples"], "speedup": dense_feat_s / af["time_s"]}
    hess = {"athena_s": ah["time_s"], "dense_s": dh["time_s"],
            "athena_fit_s": ah["fit_s"], "dense_fit_s": dh["fit_s"],
            "speedup": dh["time_s"] / ah["time_s"]}
    a_total, d_total = af["time_s"] + ah["time_s"], dense_feat_s + dh["time_s"]
    return {
        "K": k, "tasks": af["tasks"], "demos": af["episodes"], "N": af["samples"],
        "P": af["dim"], "params": af["params"], "params_projected": af["params_projected"],
        "draws": af["draws"], "rank": ah["rank"],
        "featurize": feat, "hessian": hess,
        "total": {"athena_s": a_total, "dense_s": d_total, "speedup": d_total / a_total},
        "peak_rss_mb": {m: r[m]["stage_peak_rss_mb"] for m in r},
        "incremental_rss_mb": {m: r[m]["incremental_rss_mb"] for m in r},
        "feature_max_rel_err": df["max_rel_err"],
        "loadavg_1min": {m: r[m]["loadavg_1min"] for m in r},
    }


def _fmt_s(x: float) -> str:
    if x >= 3600:
        return f"{x / 3600:.2f} h"
    if x >= 60:
        return f"{x / 60:.1f} min"
    return f"{x:.2f} s"


def markdown(p: dict[str, Any]) -> str:
    s, summ = p["settings"], p["summary"]
    cols = [f"K={r['K']} (N={r['N']})" for r in summ]
    ext = "†" if any(r["featurize"]["dense_extrapolated"] for r in summ) else ""
    table1 = common.markdown_table(["method", *cols], [
        [f"w/o acceleration{ext}", *[_fmt_s(r["total"]["dense_s"]) for r in summ]],
        ["ATHENA", *[_fmt_s(r["total"]["athena_s"]) for r in summ]],
        ["speedup", *[f"**{r['total']['speedup']:.0f}x**" for r in summ]],
    ])
    stage_rows = []
    for r in summ:
        f, h = r["featurize"], r["hessian"]
        mem, inc, load = r["peak_rss_mb"], r["incremental_rss_mb"], r["loadavg_1min"]
        stage_rows.append([
            r["K"], r["N"], "featurization",
            _fmt_s(f["dense_s"]) + ("†" if f["dense_extrapolated"] else ""),
            _fmt_s(f["athena_s"]), f"{f['speedup']:.0f}x",
            f"{mem['dense_feat']:.0f} / {mem['athena_feat']:.0f}",
            f"{inc['dense_feat']:.0f} / {inc['athena_feat']:.0f}",
            f"{load['dense_feat']:.1f} / {load['athena_feat']:.1f}"])
        stage_rows.append([
            r["K"], r["N"], "Hessian (fit + S)", _fmt_s(h["dense_s"]), _fmt_s(h["athena_s"]),
            f"{h['speedup']:.1f}x", f"{mem['dense_hess']:.0f} / {mem['athena_hess']:.0f}",
            f"{inc['dense_hess']:.0f} / {inc['athena_hess']:.0f}",
            f"{load['dense_hess']:.1f} / {load['athena_hess']:.1f}"])
    table2 = common.markdown_table(
        ["K", "N", "stage", "w/o acceleration", "ATHENA", "speedup",
         "peak RSS MB dense / ATHENA", "incremental MB dense / ATHENA",
         "load avg dense / ATHENA"], stage_rows)
    big = max(summ, key=lambda r: r["N"])
    verdict = (f"Target >= 100x on the largest setting (K={big['K']}, N={big['N']}): "
               f"{big['total']['speedup']:.0f}x, "
               f"{'met' if big['total']['speedup'] >= 100 else 'MISSED'}.")
    first = summ[0]
    return (
        f"Command: `{p['command']}`  \nMachine: {p['machine']}  \nDate: {p['date']}\n\n"
        f"Flow-matching policy (`athena_ros.policy`, preset `{s['preset']}`, "
        f"{first['params'] / 1e6:.2f}M parameters, {first['params_projected'] / 1e6:.2f}M in "
        f"the projected nn.Linear layers), P = {first['P']} features, M = {first['draws']} "
        f"(tau, eps) draws per sample, RTA rank r = {first['rank']} (config "
        f"`{s['influence']}`); {s['demos']} simulated demos per task (defect mix `{s['mix']}`); "
        f"the first K of {', '.join(ALL_TASKS)}; float32, {s['threads']} thread(s) per "
        f"process, each (K, method, stage) in a fresh process, niced, on 2 cores shared with "
        f"other jobs (the 1-minute load average at the end of each measurement is listed). "
        f"Featurization: the N training "
        f"samples' features (ATHENA: Eq. 5, batches of the config's batch size within "
        f"episodes; w/o acceleration: torch.func per-sample gradients in batches of "
        f"{s['dense_batch']}, then Omega = P_in ⊗ P_out in 256 MB row blocks). Hessian: fit "
        f"(dense: G^T G + lambda I and its Cholesky factor; ATHENA: RTA) plus S[j, i] over the "
        f"demos' summed features. Largest max relative difference of the dense and ATHENA "
        f"features on the dense samples: "
        f"{max(r['feature_max_rel_err'] for r in summ):.1e}.\n\n"
        f"Total influence computation (featurization + Hessian):\n\n{table1}\n\n"
        f"Per stage, with peak memory (the process's peak RSS during the stage: VmHWM, reset "
        f"when the stage starts) and incremental memory (that peak minus the RSS at the start, "
        f"after loading the policy and the samples):\n\n{table2}\n\n"
        + (f"† extrapolated: the dense featurization was timed on the first "
           f"{first['featurize']['dense_measured_samples']} samples and scaled linearly to N "
           f"(its cost per sample does not depend on N).\n\n" if ext else "")
        + verdict + "\n"
    )


# --- worker (runs in its own process) -------------------------------------------------------


def _load(spec: dict[str, Any]):
    import torch

    from athena_ros.episodes import load_episodes
    from athena_ros.episodes.facts import KIND_DEMO
    from athena_ros.influence.config import InfluenceConfig
    from athena_ros.policy.adapter import FlowMatchingAdapter
    from athena_ros.policy.checkpoint import load_policy

    torch.set_num_threads(spec["threads"])
    cfg = InfluenceConfig.from_yaml(spec["influence"])
    if spec["k"]:
        cfg = dataclasses.replace(
            cfg, projection=dataclasses.replace(cfg.projection, k_in=spec["k"], k_out=spec["k"]))
    adapter = FlowMatchingAdapter(load_policy(spec["ckpt"]))
    episodes, _ = load_episodes(spec["data"], kind=KIND_DEMO)
    episodes = sorted((e for e in episodes if e.task in spec["tasks"]),
                      key=lambda e: e.episode_id)
    return cfg, adapter, episodes


def _blocks(path: str, dim: int, rows: int):
    """BlockSource over a raw float32 (N x P) file, ``rows`` rows per block."""
    import numpy as np

    def blocks():
        with open(path, "rb") as fh:
            while True:
                block = np.fromfile(fh, dtype=np.float32, count=rows * dim)
                if block.size == 0:
                    return
                yield block.reshape(-1, dim)

    return blocks


def _reset_peak() -> None:
    """Reset the kernel's peak-RSS mark (VmHWM) of this process (Linux >= 4.0)."""
    with open("/proc/self/clear_refs", "w") as fh:
        fh.write("5")


def _stage_peak_kb() -> int:
    """VmHWM: peak RSS since the last :func:`_reset_peak`, in KiB."""
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    raise RuntimeError("no VmHWM in /proc/self/status")


def _start_stage() -> int:
    """RSS now (KiB), after resetting the peak mark: the measured stage starts here."""
    _reset_peak()
    return common.current_rss_kb()


def _worker(spec: dict[str, Any]) -> dict[str, Any]:
    import numpy as np
    import torch

    from athena_ros.influence.dense import dense_features, per_sample_grads
    from athena_ros.influence.featurize import KroneckerFeaturizer, coverage
    from athena_ros.influence.rta import fit_hessian

    logging.disable(logging.INFO)
    method = spec["method"]
    cfg, adapter, episodes = _load(spec)
    feat = KroneckerFeaturizer(adapter.model, cfg.projection)
    dim = feat.feature_dim
    covered, total = coverage(adapter.model, feat.layers)
    f = cfg.featurize
    out: dict[str, Any] = {"method": method, "tasks": len(spec["tasks"]), "dim": dim,
                           "episodes": len(episodes), "params": total,
                           "params_projected": covered, "draws": f.num_draws,
                           "threads": torch.get_num_threads()}
    if method == "athena_feat":
        per_episode = [adapter.episode_samples(e) for e in episodes]
        feat.features(adapter, per_episode[0][:2], "training_loss", f.num_draws, f.seed)
        base = _start_stage()
        sums = np.zeros((len(episodes), dim), dtype=np.float64)
        elapsed, n = 0.0, 0
        with open(spec["g"], "wb") as fh:
            for i, samples in enumerate(per_episode):
                for start in range(0, len(samples), f.batch_size):
                    chunk = samples[start: start + f.batch_size]
                    t0 = time.perf_counter()
                    rows = feat.features(adapter, chunk, "training_loss", f.num_draws, f.seed)
                    elapsed += time.perf_counter() - t0
                    block = rows.detach().numpy().astype(np.float32)
                    sums[i] += block.sum(axis=0)
                    block.tofile(fh)
                    n += len(chunk)
        np.save(spec["sums"], sums)
        out.update(samples=n, time_s=elapsed)
    elif method == "dense_feat":
        samples = [x for e in episodes for x in adapter.episode_samples(e)]
        total_samples = len(samples)
        samples = samples[: spec["dense_samples"]]
        per_sample_grads(adapter, feat.layers, samples[:1], "training_loss", f.num_draws,
                         f.seed)  # torch.func's first-call cost is not timed
        base = _start_stage()
        rows, elapsed = [], 0.0
        for start in range(0, len(samples), spec["dense_batch"]):
            chunk = samples[start: start + spec["dense_batch"]]
            t0 = time.perf_counter()
            rows.append(dense_features(adapter, feat.layers, chunk, "training_loss",
                                       f.num_draws, f.seed))
            elapsed += time.perf_counter() - t0
        dense = torch.cat(rows).numpy()
        athena = np.fromfile(spec["g"], dtype=np.float32, count=len(samples) * dim)
        athena = athena.reshape(len(samples), dim)
        err = np.abs(dense - athena).max() / max(np.abs(athena).max(), 1e-30)
        out.update(samples=len(samples), total_samples=total_samples, time_s=elapsed,
                   time_per_sample_s=elapsed / len(samples), max_rel_err=float(err))
    else:
        sums = np.load(spec["sums"])
        base = _start_stage()
        hcfg = dataclasses.replace(cfg.hessian, method="rta" if method == "athena_hess"
                                   else "dense")
        t0 = time.perf_counter()
        hessian = fit_hessian(_blocks(spec["g"], dim, cfg.store.block_rows), hcfg)
        fit = time.perf_counter() - t0
        s = hessian.score(sums, sums)
        out.update(time_s=time.perf_counter() - t0, fit_s=fit, rank=hcfg.rank,
                   rows=hessian.n_rows, score_abs_mean=float(np.abs(s).mean()))
    out.update(peak_rss_mb=common.peak_rss_kb() / 1024,
               stage_peak_rss_mb=_stage_peak_kb() / 1024,
               incremental_rss_mb=(_stage_peak_kb() - base) / 1024,
               loadavg_1min=os.getloadavg()[0])
    return out


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--worker":
        print(json.dumps(_worker(json.loads(sys.argv[2]))))
