"""``athena-ros bench featurize``: ATHENA's Eq. 5 featurizer vs the dense reference.

Same samples, same (tau, eps) draws, same projection (dense ``Omega = P_in ⊗ P_out``): per-sample
time, peak memory and their ratio, plus ATHENA against a plain forward+backward of the training
loss over the same batch (the floor it cannot beat). Model: a residual MLP velocity field over
the flattened action chunk (like the project's flow-matching policy) with 4 projected
``width x width`` blocks; P = 4 * k^2. ``--vla`` instead runs the VLA-sized transformer action
expert (``athena_ros.policy.vla``, ~137M parameters, 64 projected layers in ``blocks.*``,
P = 64 * k^2, 16384 by default) into its own RESULTS.md section. Each (method, model, P) runs
in a fresh process (``common.run_worker``) so its peak RSS is its own.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import statistics
import sys
import time
from typing import Any

from . import common

logger = logging.getLogger(__name__)

OBS_DIM, HORIZON, ACT_DIM, BLOCKS = 14, 16, 14, 4
MODEL_NAMES = {"mlp": "MLP", "vla": "VLA", "vla-tiny": "VLA (tiny)"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    common.add_common_arguments(parser, "featurize")
    parser.add_argument("--widths", type=int, nargs="+", default=[512, 1024, 2304],
                        help="Block widths; parameters ~ 4 * width^2 (1M, 4M, 21M).")
    parser.add_argument("--dims", type=int, nargs="+", default=[1024, 4096],
                        help="Feature dimensions P (4 layers x k x k, k = sqrt(P / 4)).")
    parser.add_argument("--batch", type=int, default=32, help="ATHENA / fwd+bwd batch size.")
    parser.add_argument("--dense-batch", type=int, default=4,
                        help="Samples timed for the dense reference (one vmap batch).")
    parser.add_argument("--draws", type=int, default=1, help="(tau, eps) draws per sample.")
    parser.add_argument("--reps", type=int, default=9, help="Timed repetitions (median).")
    parser.add_argument("--vla", action="store_true",
                        help="Run the VLA-sized transformer (policy.vla preset 'vla') instead of "
                        "the MLP sweep; its own RESULTS.md section.")
    parser.add_argument("--vla-dims", type=int, nargs="+", default=[16384],
                        help="P for the VLA model (64 layers x k x k).")
    parser.add_argument("--vla-batch", type=int, default=8, help="VLA ATHENA / fwd+bwd batch.")
    parser.add_argument("--vla-reps", type=int, default=3, help="VLA timed repetitions.")


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    preset = "vla"
    if args.quick:
        args.widths, args.dims, args.batch, args.dense_batch, args.reps = [64], [64], 4, 2, 2
        preset, args.vla_dims, args.vla_batch, args.vla_reps = "vla-tiny", [64], 4, 2
    module = "athena_ros.bench.featurize"
    models = [] if args.vla else [
        ("mlp", w, args.dims, args.batch, args.dense_batch, args.reps, BLOCKS)
        for w in args.widths]
    if args.vla:
        from athena_ros.policy.vla import VLA_PRESETS

        vla = VLA_PRESETS[preset]
        models.append((preset, vla.width, args.vla_dims, args.vla_batch, args.dense_batch,
                       args.vla_reps, 8 * vla.depth))
    rows: list[dict[str, Any]] = []
    for model, width, dims, batch_size, dense_batch, model_reps, layers in models:
        base = {"model": model, "width": width, "draws": args.draws}
        fb = common.run_worker(module, {**base, "method": "fwdbwd", "batch": batch_size,
                                        "reps": model_reps, "dim": None})
        rows.append(fb)
        for dim in dims:
            k = round((dim / layers) ** 0.5)
            if layers * k * k != dim:
                raise ValueError(f"P={dim} is not {layers} * k^2 ({model})")
            for method, batch, reps in (("athena", batch_size, model_reps),
                                        ("dense", dense_batch, 1)):
                res = common.run_worker(module, {**base, "method": method, "batch": batch,
                                                 "reps": reps, "dim": dim, "k": k})
                rows.append(res)
                logger.info("%s", res)
    summary = _summary(rows)
    payload = {**common.header(common.command_line()), "args": {
        k: v for k, v in vars(args).items() if not k.startswith("_") and k != "func"},
        "results": rows, "summary": summary}
    common.write_json(args.out, payload)
    if args.results:
        heading = "Featurization: ATHENA vs dense" + (", VLA-sized model" if args.vla else "")
        common.update_section(args.results, heading, _markdown(payload))
    return 0


def _summary(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    out = []
    for r in rows:
        if r["method"] != "athena":
            continue
        same = [d for d in rows if d.get("model", "mlp") == r.get("model", "mlp")
                and d["width"] == r["width"]]
        dense = next(d for d in same if d["method"] == "dense" and d["dim"] == r["dim"])
        fb = next(d for d in same if d["method"] == "fwdbwd")
        floor = r["fwdbwd_interleaved_time_per_sample_s"]
        out.append({
            "model": r.get("model", "mlp"), "width": r["width"], "params": r["params"],
            "params_projected": r["params_projected"],
            "dim": r["dim"], "batch": r["batch"],
            "athena_ms": 1e3 * r["time_per_sample_s"], "dense_ms": 1e3 * dense["time_per_sample_s"],
            "fwdbwd_ms": 1e3 * floor,
            "speedup_vs_dense": dense["time_per_sample_s"] / r["time_per_sample_s"],
            "athena_over_fwdbwd": r["time_per_sample_s"] / floor,
            "load_athena": r["loadavg_1min"], "load_dense": dense["loadavg_1min"],
            "athena_peak_mb": r["peak_rss_mb"], "dense_peak_mb": dense["peak_rss_mb"],
            "athena_incr_mb": r["incremental_rss_mb"], "dense_incr_mb": dense["incremental_rss_mb"],
            "fwdbwd_incr_mb": fb["incremental_rss_mb"],
        })
    return out


def _model_text(a: dict[str, Any]) -> str:
    if a.get("vla"):
        return ("`athena_ros.policy.vla` transformer action expert (preset `vla`: width 1024, "
                "8 blocks of adaLN + q/k/v/o attention + SwiGLU MLP, 4 prefix + 16 action tokens), "
                "its 64 `blocks.*` layers projected (P = 64 k^2; k_in = k_out = 16 at P = 16384); "
                "the state/prefix/action embeddings and the head are not.")
    return (f"Residual-MLP velocity field over the flattened chunk (obs {OBS_DIM}, H={HORIZON}, "
            f"A={ACT_DIM}), {BLOCKS} projected width x width blocks (embed/head not projected).")


def _markdown(p: dict[str, Any]) -> str:
    a = p["args"]
    reps, batch = (a["vla_reps"], a["vla_batch"]) if a.get("vla") else (a["reps"], a["batch"])
    table = common.markdown_table(
        ["model", "params (projected)", "P", "ATHENA ms/sample", "dense ms/sample", "speedup",
         "fwd+bwd ms/sample", "ATHENA / fwd+bwd", "peak RSS MB ATHENA / dense",
         "incremental MB ATHENA / dense / fwd+bwd", "load avg ATHENA / dense"],
        [[MODEL_NAMES.get(s.get("model", "mlp"), s.get("model")),
          f"{s['params'] / 1e6:.2f}M ({s['params_projected'] / 1e6:.2f}M)", s["dim"],
          f"{s['athena_ms']:.3f}", f"{s['dense_ms']:.0f}", f"{s['speedup_vs_dense']:.0f}x",
          f"{s['fwdbwd_ms']:.3f}", f"{s['athena_over_fwdbwd']:.2f}x",
          f"{s['athena_peak_mb']:.0f} / {s['dense_peak_mb']:.0f}",
          f"{s['athena_incr_mb']:.0f} / {s['dense_incr_mb']:.0f} / {s['fwdbwd_incr_mb']:.0f}",
          f"{s['load_athena']:.1f} / {s['load_dense']:.1f}"]
         for s in p["summary"]],
    )
    return (
        f"Command: `{p['command']}`  \nMachine: {p['machine']}  \nDate: {p['date']}\n\n"
        f"{_model_text(a)} "
        f"{a['draws']} (tau, eps) draw(s) per sample, float32. ATHENA and fwd+bwd (backward of "
        f"the summed loss with all parameter gradients): median of {reps} batches of "
        f"{batch} samples, timed interleaved in one process; dense (torch.func "
        f"vmap(grad), then Omega = P_in ⊗ P_out generated in 256 MB row blocks): one batch of "
        f"{a['dense_batch']} samples. Peak memory: ru_maxrss of a fresh process per row; "
        f"incremental = peak minus RSS after set-up. The 2 cores are shared with other jobs; "
        f"the 1-minute load average during each measurement is listed.\n\n{table}\n"
        f"{_verdict(p['summary'])}"
    )


def _verdict(summary: list[dict[str, Any]]) -> str:
    """Targets: >= 300x vs dense at ~20M params and P = 4096; <= 1.5x fwd+bwd."""
    mlp = [s for s in summary if s.get("model", "mlp") == "mlp"]
    vla = "".join(
        f"\nVLA ({s['params'] / 1e6:.0f}M params, P={s['dim']}): {s['speedup_vs_dense']:.0f}x "
        f"vs dense, {s['athena_over_fwdbwd']:.2f}x fwd+bwd; incremental memory "
        f"{s['athena_incr_mb']:.0f} MB (ATHENA, batch of {s['batch']}) vs "
        f"{s['dense_incr_mb']:.0f} MB (dense).\n" for s in summary if s not in mlp)
    if not mlp:
        return vla
    big = max(mlp, key=lambda s: (s["params"], s["dim"]))
    worst = max(mlp, key=lambda s: s["athena_over_fwdbwd"])
    ok_speed = big["speedup_vs_dense"] >= 300
    ok_floor = worst["athena_over_fwdbwd"] <= 1.5
    return (
        f"\nTarget >= 300x vs dense at the largest model ({big['params'] / 1e6:.1f}M params, "
        f"P={big['dim']}): {big['speedup_vs_dense']:.0f}x, {'met' if ok_speed else 'MISSED'}. "
        f"Target ATHENA <= 1.5x fwd+bwd: worst {worst['athena_over_fwdbwd']:.2f}x "
        f"({worst['params'] / 1e6:.1f}M params, P={worst['dim']}), "
        f"{'met' if ok_floor else 'MISSED'}.\n"
    )


# --- worker (runs in its own process) -------------------------------------------------------


def _mlp(width: int, batch: int) -> tuple[Any, Any, list[Any]]:
    """(velocity MLP of ``BLOCKS`` residual blocks, its flow-matching adapter, ``batch``
    seeded samples): the benchmark's own policy, so its size is a free parameter."""
    import torch
    from torch import nn

    class Block(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.fc = nn.Linear(width, width)

        def forward(self, h):
            return h + torch.nn.functional.silu(self.fc(h))

    class Velocity(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.embed = nn.Linear(OBS_DIM + HORIZON * ACT_DIM + 1, width)
            self.blocks = nn.Sequential(*[Block() for _ in range(BLOCKS)])
            self.head = nn.Linear(width, HORIZON * ACT_DIM)

        def forward(self, obs, x, tau):
            h = self.embed(torch.cat([obs, x.flatten(1), tau[:, None]], dim=1))
            return self.head(self.blocks(h)).reshape(x.shape)

    class Sample:
        def __init__(self, i: int) -> None:
            g = torch.Generator().manual_seed(i)
            self.sample_id = f"bench:{i}"
            self.obs = torch.randn(OBS_DIM, generator=g)
            self.actions = torch.randn(HORIZON, ACT_DIM, generator=g)

    class Adapter:
        noise_shape = (HORIZON, ACT_DIM)

        def __init__(self, model) -> None:
            self.model = model

        def collate(self, samples):
            return {"obs": torch.stack([s.obs for s in samples]),
                    "actions": torch.stack([s.actions for s in samples])}

        def training_loss(self, batch, tau, eps):
            a = batch["actions"][:, None]
            b, m = tau.shape
            t = tau[..., None, None]
            x = t * eps + (1 - t) * a
            obs = batch["obs"][:, None].expand(b, m, -1).reshape(b * m, -1)
            v = self.model(obs, x.reshape(b * m, HORIZON, ACT_DIM), tau.reshape(b * m))
            return ((v.reshape(x.shape) - (eps - a)) ** 2).sum(dim=(-1, -2)).mean(dim=1)

    model = Velocity()
    return model, Adapter(model), [Sample(i) for i in range(batch)]


def _model(spec: dict[str, Any]) -> tuple[Any, Any, list[Any], Any]:
    """(model, adapter, samples, projection config) of a worker's ``spec``."""
    from athena_ros.influence.config import ProjectionConfig

    k = spec.get("k") or 1
    if spec.get("model", "mlp") == "mlp":
        model, adapter, samples = _mlp(spec["width"], spec["batch"])
        return model, adapter, samples, ProjectionConfig(k_in=k, k_out=k, layers=["blocks.*.fc"])
    from athena_ros.policy.vla import VLA_PRESETS, VLAActionExpert, VLAAdapter, synthetic_samples

    model = VLAActionExpert(VLA_PRESETS[spec["model"]])
    samples = synthetic_samples(model.config, spec["batch"])
    return model, VLAAdapter(model), samples, ProjectionConfig(k_in=k, k_out=k,
                                                                layers=["blocks.*"])


def _worker(spec: dict[str, Any]) -> dict[str, Any]:
    import torch

    from athena_ros.influence.adapter import draw_noise
    from athena_ros.influence.dense import dense_features, per_sample_grads
    from athena_ros.influence.featurize import KroneckerFeaturizer, coverage

    torch.manual_seed(0)
    method, draws = spec["method"], spec["draws"]
    model, adapter, samples, cfg = _model(spec)
    logging.disable(logging.INFO)
    feat = KroneckerFeaturizer(model, cfg)
    covered, total = coverage(model, feat.layers)

    def athena():
        feat.features(adapter, samples, "training_loss", draws, 0)

    def dense():
        dense_features(adapter, feat.layers, samples, "training_loss", draws, 0)

    def fwdbwd():
        batch = adapter.collate(samples)
        tau, eps = draw_noise([s.sample_id for s in samples], draws, adapter.noise_shape, 0)
        model.zero_grad(set_to_none=True)
        adapter.training_loss(batch, tau, eps).sum().backward()

    # ATHENA is timed interleaved with fwd+bwd, rep by rep, so that load from other jobs on
    # the shared cores affects both sides of their ratio alike.
    steps = {"athena": {"athena": athena, "fwdbwd": fwdbwd}, "dense": {"dense": dense},
             "fwdbwd": {"fwdbwd": fwdbwd}}[method]
    base = common.current_rss_kb()
    if method == "dense":  # warm up torch.func on one sample: its first-call cost is not timed
        per_sample_grads(adapter, feat.layers, samples[:1], "training_loss", draws, 0)
    else:
        for step in steps.values():
            step()  # warm-up
    times: dict[str, list[float]] = {name: [] for name in steps}
    for _ in range(spec["reps"]):
        for name, step in steps.items():
            t0 = time.perf_counter()
            step()
            times[name].append(time.perf_counter() - t0)
    peak = common.peak_rss_kb()
    per_sample = {n: statistics.median(t) / spec["batch"] for n, t in times.items()}
    return {
        "method": method, "model": spec.get("model", "mlp"), "width": spec["width"],
        "dim": spec.get("dim"), "batch": spec["batch"],
        "draws": draws, "params": total, "params_projected": covered, "reps": spec["reps"],
        "time_per_sample_s": per_sample[method], "times_s": times[method],
        "fwdbwd_interleaved_time_per_sample_s": per_sample.get("fwdbwd"),
        "peak_rss_mb": peak / 1024, "incremental_rss_mb": (peak - base) / 1024,
        "threads": torch.get_num_threads(), "loadavg_1min": os.getloadavg()[0],
    }


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--worker":
        print(json.dumps(_worker(json.loads(sys.argv[2]))))
