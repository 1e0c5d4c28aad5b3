"""``athena-ros bench hessian``: RTA (Eq. 6) vs the dense damped inverse (Eq. 3).

Synthetic G (N x P) with a power-law spectrum ``s_i = i^-decay`` (i <= min(P, 1024)) in a random
orthonormal basis, grouped into demos of ``--episode-len`` rows; rollout features are summed
rows of the same distribution with random +/-1 returns. Both methods stream G from a raw
float32 file in row blocks (read ahead by a thread into 3 reusable buffers, so RSS reflects
the method and not a memory map), then score ``S[j, i]`` on summed features and rank demos by
Eq. 2. Reported: median time of fit + scoring, peak RSS (fresh process per row, ``common``),
the agreement of the top-50% selection with the dense one
(|kept_rta ∩ kept_dense| / |kept_dense|), and the bare pass ``G^T (G Q)`` with Q of RTA's
width (``rta.one_pass``), the floor of RTA's streaming. Above ``--dense-max-dim`` the dense
stage (O(N P^2) time, O(P^2) memory) is not run to the end: its Gram accumulation is timed on
the first ``--dense-rows`` rows, scaled linearly to N, and added to the measured Cholesky of
that P x P Gram and the measured scoring (marked "extrapolated"; ``--dense-chol-dim`` times
those two on a leading block and scales them by (P / size)^3 and ^2).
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

from . import common
from .hessian_report import markdown

logger = logging.getLogger(__name__)



def add_arguments(parser: argparse.ArgumentParser) -> None:
    common.add_common_arguments(parser, "hessian")
    parser.add_argument("--sizes", type=int, nargs="+", default=[20000, 50000, 200000],
                        help="N: rows of G (training timesteps).")
    parser.add_argument("--dims", type=int, nargs="+", default=[1024, 4096], help="P values.")
    parser.add_argument("--ranks", type=int, nargs="+", default=[32, 64], help="RTA ranks r.")
    parser.add_argument("--oversampling", type=int, default=8, help="RTA oversampling p.")
    parser.add_argument("--power-iters", type=int, default=0, help="RTA power iterations q.")
    parser.add_argument("--decay", type=float, default=1.5, help="Spectrum s_i = i^-decay.")
    parser.add_argument("--episode-len", type=int, default=200, help="Rows per demo.")
    parser.add_argument("--rollouts", type=int, default=100, help="Rollouts (50 rows each).")
    parser.add_argument("--block-rows", type=int, default=8192, help="Rows per streamed block.")
    parser.add_argument("--reps", type=int, default=3, help="Timed repetitions (median).")
    parser.add_argument("--data-dir", default="build/bench/hessian_data",
                        help="Where the synthetic G files are cached.")
    parser.add_argument("--dense-max-dim", type=int, default=8192,
                        help="Above this P, the dense time is extrapolated from measured parts.")
    parser.add_argument("--dense-rows", type=int, default=2048,
                        help="Rows whose Gram is timed when the dense time is extrapolated.")
    parser.add_argument("--dense-chol-dim", type=int, default=None,
                        help="When extrapolating: time the Cholesky and solve on the leading "
                        "block of this size, scaled by (P / size)^3 and ^2 (default: all of P).")


def run(args: argparse.Namespace) -> int:
    import numpy as np

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.quick:
        args.sizes, args.dims, args.ranks, args.episode_len = [2000], [64, 128], [8], 20
        args.dense_max_dim, args.dense_rows, args.dense_chol_dim = 64, 500, 64
        args.rollouts, args.reps, args.block_rows = 10, 1, 512
        args.data_dir = str(Path(args.out).parent / "hessian_quick_data")
    module = "athena_ros.bench.hessian"
    rows: list[dict[str, Any]] = []
    summary = []
    for dim in args.dims:
        for n in args.sizes:
            data = _make_data(Path(args.data_dir), n, dim, args)
            spec = {"data": str(data), "n": n, "dim": dim, "oversampling": args.oversampling,
                    "power_iters": args.power_iters, "block_rows": args.block_rows,
                    "reps": args.reps, "dense_rows": min(args.dense_rows, n),
                    "dense_chol_dim": min(args.dense_chol_dim or dim, dim)}
            extrapolated = dim > args.dense_max_dim
            dense = "dense~" if extrapolated else "dense"
            methods = [dense] + [f"{v}@{r}" for r in args.ranks for v in ("rta", "rta+compl")]
            methods.append(f"rta+compl@{max(args.ranks)}:float64")
            methods += [f"onepass@{r}" for r in args.ranks]
            # Memory and selections: one fresh process per method. Times: all methods in one
            # process, interleaved rep by rep, so load from other jobs hits them alike (the
            # extrapolated dense stage is timed once, in its own process).
            res = {m: common.run_worker(module, {**spec, "methods": [m], "reps": 1})[m]
                   for m in methods}
            timed = common.run_worker(module, {**spec, "methods": [m for m in methods
                                                                   if m != "dense~"]})
            timed.setdefault(dense, res[dense])
            half = (n // args.episode_len) // 2
            keep = {m: set(np.argsort(-np.asarray(r.pop("influence")), kind="stable")[:half])
                    for m, r in res.items() if "influence" in r}
            for m, r in res.items():
                r.update(time_s=timed[m]["time_s"], times_s=timed[m]["times_s"],
                         loadavg_1min=timed[m]["loadavg_1min"], n=n, dim=dim)
                r["agreement_top50"] = (len(keep[m] & keep["dense"]) / len(keep["dense"])
                                        if m in keep and "dense" in keep else None)
                r["speedup_vs_dense"] = timed[dense]["time_s"] / timed[m]["time_s"]
                rows.append(r)
                logger.info("%s", r)
            variants = [(r, "float32") for r in args.ranks] + [(max(args.ranks), "float64")]
            for rank, dtype in variants:
                suffix = "" if dtype == "float32" else ":float64"
                pairs = [("dense", dense), ("compl", f"rta+compl@{rank}{suffix}")]
                if not suffix:
                    pairs += [("rta", f"rta@{rank}"), ("onepass", f"onepass@{rank}")]
                entry = {"n": n, "dim": dim, "rank": rank, "rta_dtype": dtype,
                         "dense_extrapolated": extrapolated,
                         "loadavg_1min": timed[dense]["loadavg_1min"]}
                for key, m in pairs:
                    entry.update({f"{key}_{k}": res[m][k] for k in (
                        "time_s", "peak_rss_mb", "incremental_rss_mb", "agreement_top50",
                        "speedup_vs_dense") if res[m][k] is not None})
                if extrapolated:
                    entry.update({f"dense_{k}": res[dense][k] for k in (
                        "gram_rows", "gram_s", "cholesky_s", "score_s", "cholesky_dim")})
                summary.append(entry)
    payload = {**common.header(common.command_line()),
               "args": {k: v for k, v in vars(args).items() if not k.startswith("_")},
               "results": rows, "summary": summary}
    common.write_json(args.out, payload)
    if args.results:
        sub = (f"Spectrum s_i = i^-{args.decay}; N in {args.sizes}; P in {args.dims}; "
               f"r in {args.ranks}")
        common.update_subsection(args.results, "Hessian stage: RTA vs dense", sub,
                                 markdown(payload))
    return 0


def _make_data(root: Path, n: int, dim: int, args: argparse.Namespace) -> Path:
    """Write (once) G as raw float32, demo sums, rollout sums and returns under ``root``."""
    import numpy as np

    if n % args.episode_len:
        raise ValueError(f"N={n} is not a multiple of --episode-len {args.episode_len}")
    path = root / f"n{n}_p{dim}_d{args.decay}_h{args.episode_len}_m{args.rollouts}"
    if (path / "done").exists():
        return path
    path.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    k0 = min(dim, 1024)
    basis, _ = np.linalg.qr(rng.standard_normal((dim, k0)))
    spec = np.arange(1, k0 + 1, dtype=np.float64) ** -args.decay
    mix = (spec[:, None] * basis.T).astype(np.float32)  # (k0, P)

    def rows(count: int) -> np.ndarray:
        return rng.standard_normal((count, k0), dtype=np.float32) @ mix

    demo_sums = np.zeros((n // args.episode_len, dim))
    per_block = args.episode_len * max(1, 8192 // args.episode_len)
    with open(path / "G.f32", "wb") as fh:
        for start in range(0, n, per_block):
            block = rows(min(per_block, n - start))
            block.tofile(fh)
            sums = block.reshape(-1, args.episode_len, dim).sum(axis=1, dtype=np.float64)
            first = start // args.episode_len
            demo_sums[first : first + sums.shape[0]] = sums
    rollout_sums = rows(args.rollouts * 50).reshape(args.rollouts, 50, dim).sum(axis=1)
    np.save(path / "demo_sums.npy", demo_sums)
    np.save(path / "rollout_sums.npy", rollout_sums.astype(np.float64))
    np.save(path / "returns.npy", rng.choice([-1.0, 1.0], size=args.rollouts))
    (path / "done").write_text("ok\n")
    return path


# --- worker (runs in its own process) -------------------------------------------------------


def _file_blocks(path: Path, n: int, dim: int, block_rows: int):
    """BlockSource over a raw float32 file; a reader thread fills 3 rotating buffers ahead.

    Reading overlaps the consumer's products (both methods get the same reader). With a
    queue of one, a buffer is refilled only after the consumer has asked for the next block.
    """
    import queue
    import threading

    import numpy as np

    def fill(fh, view) -> None:
        raw = memoryview(view).cast("B")
        got = 0
        while got < raw.nbytes:
            step = fh.readinto(raw[got:])
            if not step:
                raise EOFError(f"{path} is shorter than {n} rows of {dim} float32")
            got += step

    def blocks():
        bufs = [np.empty((block_rows, dim), dtype=np.float32) for _ in range(3)]
        ready: queue.Queue = queue.Queue(maxsize=1)
        stop = threading.Event()

        def reader() -> None:
            try:
                with open(path, "rb", buffering=0) as fh:
                    done = k = 0
                    while done < n and not stop.is_set():
                        view = bufs[k % 3][: min(block_rows, n - done)]
                        fill(fh, view)
                        ready.put(view)
                        done, k = done + view.shape[0], k + 1
                ready.put(None)
            except BaseException as exc:  # handed to the consumer
                ready.put(exc)

        thread = threading.Thread(target=reader, daemon=True)
        thread.start()
        try:
            while (item := ready.get()) is not None:
                if isinstance(item, BaseException):
                    raise item
                yield item
        finally:
            stop.set()
            while thread.is_alive():
                try:
                    ready.get(timeout=0.05)
                except queue.Empty:
                    pass

    return blocks


def _method_config(method: str, spec: dict[str, Any]):
    """'dense', 'dense~', 'rta@R', 'rta+compl@R' or 'onepass@R' -> HessianConfig."""
    from athena_ros.influence.config import HessianConfig

    if method.startswith("dense"):
        return HessianConfig(method="dense", dtype="float32")
    variant, rest = method.split("@")
    rank, _, dtype = rest.partition(":")
    return HessianConfig(method="rta", rank=int(rank), oversampling=spec["oversampling"],
                         power_iters=spec["power_iters"], complement=variant == "rta+compl",
                         dtype=dtype or "float32")


def _dense_parts(blocks, spec: dict[str, Any], cfg, rollout_sums, demo_sums, returns, lengths
                 ) -> dict[str, Any]:
    """The dense stage in measured parts: Gram of the first ``dense_rows`` rows (the same block
    products as ``fit_dense``), Cholesky of that damped P x P Gram, S[j, i] + Eq. 2; the time
    for all N rows is the Gram time scaled by N / rows plus the other two."""
    import numpy as np
    import scipy.linalg

    from athena_ros.influence.rta import DenseInverse, damping_value
    from athena_ros.influence.score import episode_scores, performance_influence

    t0 = time.perf_counter()
    gram, rows = np.zeros((spec["dim"], spec["dim"])), 0
    for block in blocks():
        b = block[: spec["dense_rows"] - rows]
        gram += b.T @ b
        rows += b.shape[0]
        if rows >= spec["dense_rows"]:
            break
    gram_s = time.perf_counter() - t0
    lam = damping_value(float(np.trace(gram)), spec["dim"], cfg)
    gram[np.diag_indices_from(gram)] += lam
    c = spec["dense_chol_dim"]  # the leading c x c block of an SPD matrix is SPD
    gram = np.ascontiguousarray(gram[:c, :c])
    t0 = time.perf_counter()
    hess = DenseInverse(scipy.linalg.cho_factor(gram, lower=True, overwrite_a=True), lam, rows)
    cholesky_s = (time.perf_counter() - t0) * (spec["dim"] / c) ** 3
    t0 = time.perf_counter()
    performance_influence(episode_scores(hess, rollout_sums[:, :c], demo_sums[:, :c]),
                          returns, lengths)
    score_s = (time.perf_counter() - t0) * (spec["dim"] / c) ** 2
    total = gram_s * spec["n"] / rows + cholesky_s + score_s
    return {"method": "dense~", "times_s": [total], "gram_rows": rows, "gram_s": gram_s,
            "cholesky_s": cholesky_s, "score_s": score_s, "cholesky_dim": c, "damping": lam,
            "loadavg_1min": os.getloadavg()[0]}


def _worker(spec: dict[str, Any]) -> dict[str, Any]:
    import numpy as np

    from athena_ros.influence.rta import array_blocks, fit_hessian, one_pass
    from athena_ros.influence.score import episode_scores, performance_influence

    data = Path(spec["data"])
    demo_sums = np.load(data / "demo_sums.npy")
    rollout_sums = np.load(data / "rollout_sums.npy")
    returns = np.load(data / "returns.npy")
    lengths = np.full(demo_sums.shape[0], spec["n"] / demo_sums.shape[0])
    blocks = _file_blocks(data / "G.f32", spec["n"], spec["dim"], spec["block_rows"])
    cfgs = {m: _method_config(m, spec) for m in spec["methods"]}
    logging.disable(logging.INFO)
    warm = np.random.default_rng(0).standard_normal((256, spec["dim"])).astype(np.float32)
    for m, cfg in cfgs.items():  # first-call set-up of BLAS / torch thread pools, not timed
        if m == "dense~":
            continue  # a P x P Cholesky is no warm-up
        fit_hessian(array_blocks(warm, 128), dataclasses.replace(cfg, rank=min(cfg.rank, 64)))
    base = common.current_rss_kb()
    out: dict[str, dict[str, Any]] = {m: {"times_s": []} for m in cfgs}
    for _ in range(spec["reps"]):
        for m, cfg in cfgs.items():
            if m == "dense~":
                out[m] = _dense_parts(blocks, spec, cfg, rollout_sums, demo_sums, returns,
                                      lengths)
                continue
            t0 = time.perf_counter()
            if m.startswith("onepass"):
                one_pass(blocks, min(cfg.rank + cfg.oversampling, spec["dim"]), spec["dim"])
                out[m]["times_s"].append(time.perf_counter() - t0)
                out[m].update(method=m, loadavg_1min=os.getloadavg()[0])
                continue
            hess = fit_hessian(blocks, cfg, dim=spec["dim"])
            s = episode_scores(hess, rollout_sums, demo_sums)
            influence = performance_influence(s, returns, lengths)
            out[m]["times_s"].append(time.perf_counter() - t0)
            out[m].update(method=m, damping=hess.damping, influence=influence.tolist(),
                          loadavg_1min=os.getloadavg()[0])
    peak = common.peak_rss_kb()
    for r in out.values():
        r.update(time_s=statistics.median(r["times_s"]), peak_rss_mb=peak / 1024,
                 incremental_rss_mb=(peak - base) / 1024)
    return out


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--worker":
        print(json.dumps(_worker(json.loads(sys.argv[2]))))
