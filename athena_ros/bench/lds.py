"""The linear datamodeling score (LDS) of the curvature variants (issue 34 item 5).

dattri's protocol (arXiv 2410.04555; TRAK's LDS): draw ``--subsets`` random subsets of the
pool's demos, each a fraction ``--alpha``; fine-tune a policy from the base on each one (the
same budget, seed and recipe as the full-data policy whose gradients the attributions use);
measure each test rollout's output on each subset's policy; predict it by the attribution
summed over the subset's demos. LDS = Spearman over subsets between the two, averaged over
the test rollouts.

* Pool: the demos of ``--tasks`` copied from a seed directory of ``bench decompose``
  (``--source``); the full-data policy is fine-tuned on them and rolled out
  (``--rollouts`` per task, saved beside the demos): the test examples.
* Measured output: ``-`` the rollout's own training loss, the flow-matching loss of its
  executed chunks with the featurization's fixed noise draws (``featurize.test_quantity:
  rollout_loss``), summed over its samples, on the subset's policy.
* Attribution ``tau(j, i) = S[j, i]`` of each ``bench.curvature`` variant on the full-data
  policy (one featurization, draw set 0); S's sign for ``rollout_loss`` is "decrease of the
  rollout's loss", so ``sum_{i in subset} S[j, i]`` predicts ``-loss`` up to a constant.
  ``same_task`` (1 for a demo of the rollout's task) is a reference, not a candidate.

Every stage is saved in ``--work`` and skipped when present (each subset's checkpoint, its
losses, each variant's S), so a killed run resumes. ``athena-ros bench lds`` (or
``python -m athena_ros.bench.lds``).
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

DEFAULTS: dict[str, Any] = {
    "source": "build/bench/regime/base/seed100",
    "tasks": ["lift_right", "lift_left", "place_on_target", "transfer_cube"],
    "subsets": 32, "alpha": 0.5, "steps": 400, "batch_size": 128, "preset": "small",
    "rollouts": 10, "seed": 100, "subset_seed": 0, "draws": 4, "checkpoint_every": 100,
    "init": "base", "influence": "config/influence.yaml", "retest": 16,
}
#: Settings that do not change the stored outputs (more subsets only add to them).
FREE = ("subsets", "retest", "ranks", "dampings", "dense", "jobs", "bootstrap")
REFERENCE = "same_task"
#: The pre-registered rule: a variant replaces the shipped RTA if its LDS is higher by at least
#: this much and the paired 95% interval of the difference excludes 0.
MARGIN = 0.05


def lds(predicted: np.ndarray, measured: np.ndarray) -> np.ndarray:
    """Per test example j: the Spearman over subsets (rows) of ``predicted[:, j]`` against
    ``measured[:, j]``; NaN where either column is constant."""
    from scipy.stats import rankdata

    p = rankdata(np.asarray(predicted, dtype=np.float64), axis=0)
    m = rankdata(np.asarray(measured, dtype=np.float64), axis=0)
    p, m = p - p.mean(axis=0), m - m.mean(axis=0)
    denom = np.sqrt((p * p).sum(axis=0) * (m * m).sum(axis=0))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(denom > 0, (p * m).sum(axis=0) / denom, np.nan)


def predicted(s_matrix: np.ndarray, masks: np.ndarray) -> np.ndarray:
    """(K, J): ``sum_{i in subset k} S[j, i]``; ``masks`` (K, N) is 1 for the subset's demos."""
    return np.asarray(masks, dtype=np.float64) @ np.asarray(s_matrix, dtype=np.float64).T


def bootstrap(per_j: np.ndarray, ref: np.ndarray | None = None, n: int = 2000,
              seed: int = 0) -> dict[str, float]:
    """Mean over test examples and its 95% percentile interval over resampled examples; with
    ``ref``, the paired difference ``per_j - ref`` on the same resamples."""
    x = np.asarray(per_j, dtype=np.float64) - (0.0 if ref is None else np.asarray(ref))
    x = x[np.isfinite(x)]
    idx = np.random.default_rng(seed).integers(0, len(x), size=(n, len(x)))
    means = x[idx].mean(axis=1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return {"mean": float(x.mean()), "lo": float(lo), "hi": float(hi), "n": int(len(x))}


def draw_subsets(n: int, count: int, alpha: float, seed: int) -> list[list[int]]:
    """``count`` subsets of ``range(n)``, each ``round(alpha * n)`` indices (sorted); the k-th
    depends on (seed, k) alone, so more subsets extend the same list."""
    size = max(1, round(alpha * n))
    return [sorted(np.random.default_rng([seed, k]).choice(n, size, replace=False).tolist())
            for k in range(count)]


def rollout_losses(ckpt: Path, rollouts: list[Any], draws: int, seed: int,
                   batch: int = 64) -> np.ndarray:
    """(J,) each rollout's training loss summed over its samples, on ``ckpt``, with the
    featurization's draws (``draw_noise(ids, draws, ..., seed)``), the model in eval mode."""
    import torch

    from athena_ros.influence.adapter import draw_noise
    from athena_ros.policy.adapter import FlowMatchingAdapter

    adapter = FlowMatchingAdapter.from_checkpoint(str(ckpt))
    adapter.model.eval()
    out = np.zeros(len(rollouts))
    with torch.no_grad():
        for j, ep in enumerate(rollouts):
            samples = adapter.episode_samples(ep)
            for start in range(0, len(samples), batch):
                part = samples[start:start + batch]
                tau, eps = draw_noise([x.sample_id for x in part], draws,
                                      tuple(adapter.noise_shape), seed)
                out[j] += float(adapter.training_loss(adapter.collate(part), tau, eps).sum())
    return out


def train(work: Path, s: dict[str, Any], out: Path, demo_ids: list[str]) -> None:
    """Fine-tune from ``s['init_path']`` on ``demo_ids`` of ``work/data`` (resumable; kept
    when it reached ``s['steps']``)."""
    from athena_ros.episodes import load_episodes
    from athena_ros.policy.checkpoint import read_config, read_spec
    from athena_ros.policy.config import PRESETS, PolicyConfig, TrainConfig
    from athena_ros.policy.train import train_policy

    if (out / "config.json").exists() and read_config(out).get("step") == s["steps"]:
        return
    init = s.get("init_path")
    spec = {"spec": read_spec(init)} if init else {}
    episodes, bad = load_episodes(work / "data", episode_ids=demo_ids, **spec)
    if bad or len(episodes) != len(demo_ids):
        raise RuntimeError(f"{work / 'data'}: demos not read: {[b.episode_id for b in bad]}")
    train_policy(episodes, out, PolicyConfig(**PRESETS[s["preset"]], tasks=tuple(s["tasks"])),
                 TrainConfig(steps=s["steps"], batch_size=s["batch_size"], seed=s["seed"],
                             threads=1, checkpoint_every=s["checkpoint_every"]),
                 resume=True, progress=False, init=init)


def _name(k: int, retest: bool) -> str:
    return f"k{k:03d}" + ("_seed1" if retest else "")


def subset_job(work: Path, s: dict[str, Any], k: int, demo_ids: list[str],
               retest: bool = False) -> float:
    """Train subset ``k`` and save its rollouts' losses (``losses/k<k>.json``); seconds.
    ``retest``: the same subset with another training seed (``_seed1``), the output's noise."""
    import torch

    from .common import write_json
    from .decompose import TRAIN_SEED_OFFSET
    from .decompose_scores import _episodes

    out = work / "losses" / f"{_name(k, retest)}.json"
    if out.exists():
        return 0.0
    torch.set_num_threads(1)
    t0 = time.monotonic()
    ckpt = work / "subsets" / _name(k, retest)
    train(work, {**s, "seed": s["seed"] + TRAIN_SEED_OFFSET * retest}, ckpt, demo_ids)
    _, rollouts = _episodes(str(work / "data"))
    loss = rollout_losses(ckpt, rollouts, s["draws"], 0)
    write_json(out, {"subset": k, "demo_ids": demo_ids, "seconds": time.monotonic() - t0,
                     "rollout_ids": [r.episode_id for r in rollouts], "loss": loss.tolist()})
    return time.monotonic() - t0


def prepare(work: Path, s: dict[str, Any]) -> dict[str, Any]:
    """The pool's demos copied, the full-data policy fine-tuned and rolled out."""
    import os

    from athena_ros.episodes.facts import KIND_DEMO
    from athena_ros.episodes.reader import list_episodes
    from athena_ros.policy.evaluate import evaluate

    from .common import write_json
    from .quality_defs import ROLLOUT_SEED_BASE

    marker = work / "prepared.json"
    if marker.exists():
        return json.loads(marker.read_text())
    data = work / "data"
    data.mkdir(parents=True, exist_ok=True)
    src = Path(s["source"]) / "data"
    demos = [i for i in list_episodes(src) if i.kind == KIND_DEMO and i.task in s["tasks"]]
    for info in demos:
        if not (data / info.path.name).exists():
            tmp = data / f".{info.path.name}.tmp"
            shutil.rmtree(tmp, ignore_errors=True)
            shutil.copytree(info.path, tmp)
            os.replace(tmp, data / info.path.name)
    t0 = time.monotonic()
    train(work, s, work / "ckpt" / "full", sorted(i.episode_id for i in demos))
    times = {"train_full": time.monotonic() - t0}
    for old in data.glob("rollout-*"):  # an interrupted earlier attempt
        shutil.rmtree(old)
    t1 = time.monotonic()
    result = evaluate(work / "ckpt" / "full", s["tasks"], s["rollouts"],
                      seed=ROLLOUT_SEED_BASE + 1000 * s["seed"], workers=1,
                      save_rollouts=data, progress=False)
    times["rollouts"] = time.monotonic() - t1
    write_json(work / "rollouts.json", result)
    write_json(marker, times)
    return times


def attributions(work: Path, s: dict[str, Any], todo: dict[str, dict[str, Any]]
                 ) -> dict[str, np.ndarray]:
    """Each variant's S (J, N) on the full-data policy (``bench.curvature``'s, saved under
    ``work/curvature``); the features are deleted once every variant is saved."""
    from .curvature import _matrix
    from .decompose_scores import featurized_s

    root = work / "curvature" / "features"
    if not all((work / "curvature" / f"{n}.npz").exists() for n in todo):
        feats = featurized_s(work, s, work / "ckpt" / "full", 0, root,
                             work / "curvature" / "features_s.npz")
        fits: dict[int, Any] = {}
        for name, over in todo.items():
            _matrix(work, s, name, over, feats, fits)
            logger.info("lds: %s scored", name)
    shutil.rmtree(root, ignore_errors=True)
    out = {}
    for name in todo:
        with np.load(work / "curvature" / f"{name}.npz") as z:
            out[name] = z["s"]
            demo_tasks, rollout_tasks = z["demo_tasks"], z["rollout_tasks"]
    out[REFERENCE] = (rollout_tasks[:, None] == demo_tasks[None, :]).astype(np.float64)
    return out


def study(work: Path, s: dict[str, Any], todo: dict[str, dict[str, Any]], jobs: int = 1,
          n_boot: int = 2000) -> dict[str, Any]:
    """Prepare, train every subset (``jobs`` processes), score every variant, the LDS."""
    from .curvature import SHIPPED
    from .decompose_scores import _episodes

    times = prepare(work, s)
    demos, rollouts = _episodes(str(work / "data"))
    ids = [d.episode_id for d in demos]
    subsets = draw_subsets(len(ids), s["subsets"], s["alpha"], s["subset_seed"])
    todo_jobs = [(k, False) for k in range(len(subsets))]
    todo_jobs += [(k, True) for k in range(min(s["retest"], len(subsets)))]
    _run_jobs(work, s, [(k, r, [ids[i] for i in subsets[k]]) for k, r in todo_jobs], jobs)
    masks = np.zeros((len(subsets), len(ids)))
    for k, sub in enumerate(subsets):
        masks[k, sub] = 1.0
    measured = _measured(work, range(len(subsets)), False, subsets, ids, rollouts)
    scores = attributions(work, s, todo)
    per_j = {name: lds(predicted(sm, masks), measured) for name, sm in scores.items()}
    ref = per_j.get(SHIPPED)
    rows = {}
    for name, x in per_j.items():
        rows[name] = {"lds": bootstrap(x, n=n_boot), "per_rollout": x.tolist()}
        if ref is not None and name != SHIPPED:
            rows[name]["vs_shipped"] = bootstrap(x, ref, n=n_boot)
    spread = measured.std(axis=0) / np.abs(measured.mean(axis=0))
    return {"times": times, "subsets": len(subsets), "demos": len(ids),
            "rollouts": len(rollouts), "successes": int(sum(bool(r.success) for r in rollouts)),
            "measured_relative_spread": float(np.median(spread)), "variants": rows,
            "retest": _retest(work, s, subsets, ids, rollouts, measured, n_boot)}


def _run_jobs(work: Path, s: dict[str, Any], todo: list[tuple[int, bool, list[str]]],
              jobs: int) -> None:
    """Every (subset, retest, demo ids) not yet saved, in ``jobs`` processes."""
    pending = [(work, s, k, d, r) for k, r, d in todo
               if not (work / "losses" / f"{_name(k, r)}.json").exists()]
    if jobs > 1 and len(pending) > 1:
        with ProcessPoolExecutor(jobs, mp_context=get_context("spawn")) as pool:
            done = pool.map(subset_job, *zip(*pending, strict=True))
            for a, sec in zip(pending, done, strict=True):
                logger.info("lds: subset %s done in %.0f s", _name(a[2], a[4]), sec)
    else:
        for a in pending:
            logger.info("lds: subset %s done in %.0f s", _name(a[2], a[4]), subset_job(*a))


def _measured(work: Path, ks: Any, retest: bool, subsets: list[list[int]], ids: list[str],
              rollouts: list[Any]) -> np.ndarray:
    """(K, J) the measured output ``-loss`` of the saved subsets ``ks``, checked."""
    rows = []
    for k in ks:
        got = json.loads((work / "losses" / f"{_name(k, retest)}.json").read_text())
        if got["demo_ids"] != [ids[i] for i in subsets[k]] or got["rollout_ids"] != [
                r.episode_id for r in rollouts]:
            raise RuntimeError(f"{work}: subset {k}'s saved losses are of other episodes")
        rows.append(-np.asarray(got["loss"]))  # the output: -loss, what S predicts
    return np.array(rows)


def _retest(work: Path, s: dict[str, Any], subsets: list[list[int]], ids: list[str],
            rollouts: list[Any], measured: np.ndarray, n_boot: int) -> dict[str, Any] | None:
    """The output's training-seed noise on the first ``s['retest']`` subsets: the Spearman
    over those subsets of the two seeds' outputs (a ceiling of sorts for any attribution's
    LDS on them), and the seed variance over the variance across subsets, per rollout."""
    m = min(s["retest"], len(subsets))
    if m < 3:
        return None
    other = _measured(work, range(m), True, subsets, ids, rollouts)
    ratio = (0.5 * ((other - measured[:m]) ** 2).mean(axis=0)) / measured.var(axis=0)
    return {"subsets": m, "spearman": bootstrap(lds(measured[:m], other), n=n_boot),
            "seed_over_subset_variance": float(np.median(ratio))}


def markdown(result: dict[str, Any]) -> str:
    """One row per variant: LDS mean [95% interval] and the paired difference to the shipped."""
    from .common import markdown_table
    from .curvature import SHIPPED

    def iv(b: dict[str, float], sign: str = "") -> str:
        return f"{b['mean']:{sign}.3f} [{b['lo']:{sign}.3f}, {b['hi']:{sign}.3f}]"

    rows = []
    for name, row in result["variants"].items():
        diff = row.get("vs_shipped")
        passes = "-" if diff is None or name == REFERENCE else (
            "yes" if diff["mean"] >= MARGIN and diff["lo"] > 0 else "no")
        rows.append([name + (" (shipped)" if name == SHIPPED else "")
                     + (" (reference)" if name == REFERENCE else ""), iv(row["lds"]),
                     "-" if diff is None else iv(diff, "+"), passes])
    text = markdown_table(["variant", "LDS mean [95% CI over rollouts]",
                           f"minus {SHIPPED} (paired) [95% CI]",
                           f"replaces it (>= +{MARGIN}, CI > 0)"], rows)
    if r := result.get("retest"):
        text += (f"\n\nRetest (the first {r['subsets']} subsets trained again with another "
                 f"seed): Spearman of the two seeds' outputs {iv(r['spearman'])}; seed "
                 f"variance / variance across subsets, median over rollouts "
                 f"{r['seed_over_subset_variance']:.2f}.")
    return text


def settings(args: argparse.Namespace, work: Path) -> dict[str, Any]:
    """The run's settings, checked against those stored in ``work`` (the base resolved)."""
    from athena_ros.policy.base import resolve_init

    s = {**DEFAULTS, **{k: getattr(args, k) for k in DEFAULTS if getattr(args, k, None)
                        is not None}}
    if s["seed"] < 100:
        raise SystemExit("bench lds: seeds 0-99 are kept for evaluation; choose >= 100")
    init = resolve_init(s["init"], progress=False)
    s["init_path"] = None if init is None else str(init)
    stored = work / "lds_settings.json"
    old = json.loads(stored.read_text()) if stored.exists() else {}
    if diff := {k: (old.get(k), v) for k, v in s.items()
                if old and k not in FREE and old.get(k) != v}:
        raise SystemExit(f"{work} holds a study with other settings {diff}; choose another "
                         "--work or delete it")
    work.mkdir(parents=True, exist_ok=True)
    stored.write_text(json.dumps({k: v for k, v in s.items() if k not in FREE}, indent=1))
    return s


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--work", type=Path, default=Path("build/bench/lds"))
    for key, value in DEFAULTS.items():
        kind = type(value[0]) if isinstance(value, list) else type(value)
        parser.add_argument(f"--{key.replace('_', '-')}", dest=key, type=kind, default=None,
                            nargs="+" if isinstance(value, list) else None,
                            help=f"default {value}")
    parser.add_argument("--ranks", type=int, nargs="+", default=[32, 128, 512])
    parser.add_argument("--dampings", type=float, nargs="+", default=[0.01, 0.1, 1.0])
    parser.add_argument("--dense", type=float, nargs="*", default=[],
                        help="Damping scales of the dense inverse also scored (each one "
                             "accumulates G^T G: O(N P^2)).")
    parser.add_argument("--jobs", type=int, default=1, help="Subset trainings at once.")
    parser.add_argument("--bootstrap", type=int, default=2000)
    parser.add_argument("--out", default="build/bench/lds.json")


def run(args: argparse.Namespace) -> int:
    import torch

    from .common import command_line, header, write_json
    from .curvature import variants

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: "
                        "%(message)s", datefmt="%H:%M:%S")
    torch.set_num_threads(1)
    s = settings(args, args.work)
    todo = variants(args.ranks, args.dampings, False)
    todo.update({f"dense_d{x:g}": {"method": "dense", "damping_scale": x} for x in args.dense})
    result = study(args.work, s, todo, args.jobs, args.bootstrap)
    write_json(args.out, {**header(command_line()), "settings": s, **result})
    print(markdown(result))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
