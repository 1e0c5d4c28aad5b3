"""``athena-ros bench vision``: the vision policy's featurization, Eq. 5 vs dense, and training.

The policy is the built-in one observing the simulator's three cameras (conv encoder over
``--image-size`` images + the flow-matching head of ``--preset``); samples are synthetic (the
cost does not depend on the pixels). Per sample: Kronecker features (conv and linear layers,
``influence.featurize``) vs dense per-sample gradients times the explicit projection
(``influence.dense``), with the same projection; and the time of one training step. All in
one process with one torch thread (peak memory is not compared here; ``bench featurize`` does).
"""

from __future__ import annotations

import argparse
import logging
import statistics
import time
from typing import Any

from . import common

logger = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    common.add_common_arguments(parser, "vision")
    parser.add_argument("--preset", default="small", help="policy head size")
    parser.add_argument("--image-size", default="24x32", help="HxW of each camera image")
    parser.add_argument("--k", type=int, default=32, help="k_in = k_out of the projection")
    parser.add_argument("--batch", type=int, default=32, help="Kronecker / training batch")
    parser.add_argument("--dense-batch", type=int, default=2, help="samples timed for dense")
    parser.add_argument("--reps", type=int, default=5, help="timed repetitions (median)")


def _timed(fn, reps: int) -> float:
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def measure(args: argparse.Namespace) -> dict[str, Any]:
    import numpy as np
    import torch

    from athena_ros.episodes.observation import ObservationSpec
    from athena_ros.episodes.topics import SIM_CAMERAS
    from athena_ros.influence.config import ProjectionConfig
    from athena_ros.influence.dense import dense_features
    from athena_ros.influence.featurize import KroneckerFeaturizer, coverage
    from athena_ros.policy.adapter import FlowMatchingAdapter
    from athena_ros.policy.config import PRESETS, PolicyConfig
    from athena_ros.policy.data import PolicySample
    from athena_ros.policy.flow import flow_matching_loss
    from athena_ros.policy.model import FlowMatchingPolicy

    torch.set_num_threads(1)
    torch.manual_seed(0)
    h, w = (int(v) for v in args.image_size.lower().split("x"))
    spec = ObservationSpec(object_pose=False, cameras=SIM_CAMERAS, image_size=(h, w))
    model = FlowMatchingPolicy(PolicyConfig(tasks=("lift_right",), observation=spec,
                                            **PRESETS[args.preset])).eval()
    adapter = FlowMatchingAdapter(model)
    c = model.config
    rng = np.random.default_rng(0)
    samples = [PolicySample(f"s:{i}", "lift_right", rng.normal(size=c.obs_dim),
                            rng.normal(size=(c.horizon, c.action_dim)),
                            rng.integers(0, 255, (len(spec.cameras), 3, h, w), dtype=np.uint8))
               for i in range(args.batch)]
    feat = KroneckerFeaturizer(model, ProjectionConfig(k_in=args.k, k_out=args.k))
    covered, total = coverage(model, feat.layers)
    kron_s = _timed(lambda: feat.features(adapter, samples, "training_loss", 1, 0), args.reps)
    few = samples[: args.dense_batch]
    dense_s = _timed(lambda: dense_features(adapter, feat.layers, few, "training_loss", 1, 0),
                     1)
    kron = feat.features(adapter, few, "training_loss", 1, 0)
    dense = dense_features(adapter, feat.layers, few, "training_loss", 1, 0)
    rel = float(((kron - dense).norm(dim=1) / dense.norm(dim=1)).max())
    model.train()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-4)
    batch = adapter.collate(samples)
    gen = torch.Generator().manual_seed(0)

    def step() -> None:
        tau = torch.rand(len(samples), 1, generator=gen)
        eps = torch.randn(len(samples), 1, c.horizon, c.action_dim, generator=gen)
        loss = flow_matching_loss(model, batch, tau, eps).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    step_s = _timed(step, args.reps)
    return {
        "preset": args.preset, "image_size": [h, w], "cameras": len(spec.cameras),
        "parameters": total, "covered": covered, "layers": len(feat.layers),
        "conv_layers": sum(layer.is_conv for layer in feat.layers), "P": feat.feature_dim,
        "athena_ms_per_sample": 1e3 * kron_s / len(samples),
        "dense_ms_per_sample": 1e3 * dense_s / len(few),
        "speedup": (dense_s / len(few)) / (kron_s / len(samples)),
        "max_rel_error_vs_dense": rel, "train_step_ms": 1e3 * step_s,
        "train_batch": len(samples),
    }


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.quick:
        args.preset, args.k, args.batch, args.dense_batch, args.reps = "tiny", 4, 4, 2, 1
    r = measure(args)
    payload = {**common.header(common.command_line()), "result": r}
    common.write_json(args.out, payload)
    table = common.markdown_table(
        ["params (conv layers)", "P", "ATHENA ms/sample", "dense ms/sample", "speed-up",
         "max rel. error", f"train step ms (batch {r['train_batch']})"],
        [[f"{r['parameters']} ({r['conv_layers']} of {r['layers']})", r["P"],
          f"{r['athena_ms_per_sample']:.1f}", f"{r['dense_ms_per_sample']:.0f}",
          f"{r['speedup']:.0f}x", f"{r['max_rel_error_vs_dense']:.1e}",
          f"{r['train_step_ms']:.0f}"]],
    )
    body = (f"`{payload['command']}` on {payload['machine']}, {payload['date']}; one torch "
            f"thread; {r['cameras']} cameras at {r['image_size'][0]}x{r['image_size'][1]}, "
            f"{r['covered']} of {r['parameters']} parameters projected.\n\n{table}\n")
    if args.results:
        common.update_section(args.results, "Vision policy featurization (bench vision)", body)
    print(body)
    return 0
