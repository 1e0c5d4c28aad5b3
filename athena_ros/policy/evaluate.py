"""Success rates of a checkpoint in the simulator, with 95% Wilson intervals.

Episode i of a task starts from ``sim.reset(task, seed + i)``; the default seed base is far
from the seeds demonstrations are recorded with. Episodes run in a process pool; without saved
rollouts, ``batch`` episodes of a task run in lockstep with their chunks sampled in one batch.
"""

from __future__ import annotations

import logging
import math
import multiprocessing as mp
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

from athena_ros import progress as P

log = logging.getLogger(__name__)

EVAL_SEED = 0  # demo seeds start at athena_ros.sim.dataset.DEMO_SEED_BASE

_worker: dict[str, Any] = {}


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95% for the default z)."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def paired_difference_interval(before: Sequence[bool], after: Sequence[bool],
                               z: float = 1.959964) -> tuple[float, float]:
    """Newcombe's interval (1998b, Stat. Med. 17:2635, method 10) of ``p_after - p_before``
    when outcome i of both lists is on the same episode: the two Wilson intervals combined
    with the correlation phi of the paired 2x2 table, continuity-corrected toward 0."""
    if len(before) != len(after) or not before:
        raise ValueError("paired outcomes need two lists of one non-zero length")
    n = len(before)
    pairs = list(zip(before, after, strict=True))
    both = sum(b and a for b, a in pairs)
    only_b = sum(b and not a for b, a in pairs)
    only_a = sum(a and not b for b, a in pairs)
    neither = n - both - only_b - only_a
    k_b, k_a = both + only_b, both + only_a
    p_b, p_a = k_b / n, k_a / n
    l_b, u_b = wilson_interval(k_b, n, z)
    l_a, u_a = wilson_interval(k_a, n, z)
    margins = k_b * (n - k_b) * k_a * (n - k_a)
    cross = both * neither - only_b * only_a
    cross = cross - n / 2 if cross > n / 2 else min(cross, 0)
    phi = cross / math.sqrt(margins) if margins else 0.0
    down_a, up_a, down_b, up_b = p_a - l_a, u_a - p_a, p_b - l_b, u_b - p_b
    d = p_a - p_b
    return (d - math.sqrt(down_a ** 2 - 2 * phi * down_a * up_b + up_b ** 2),
            d + math.sqrt(up_a ** 2 - 2 * phi * up_a * down_b + down_b ** 2))


def _init_worker(checkpoint: str, save_dir: str | None, threads: int, execute: int | None,
                 adapter: str | None = None, loader: Callable[..., Any] | None = None) -> None:
    import torch

    from athena_ros.lifetime import die_with_parent
    from athena_ros.policy.checkpoint import load_policy
    from athena_ros.sim import AlohaSim

    if mp.parent_process() is not None:  # a pool worker, not the caller's own process
        die_with_parent()
    torch.set_num_threads(threads)
    _worker.update(
        policy=loader(adapter, checkpoint) if adapter else load_policy(checkpoint),
        adapter=adapter,
        sim=AlohaSim(render=False),
        sims=[],
        save_dir=save_dir,
        checkpoint=checkpoint,
        execute=execute,
    )


def _run_one(task: str, seed: int, index: int) -> dict[str, Any]:
    from athena_ros.episodes import write_episode
    from athena_ros.episodes.facts import KIND_ROLLOUT
    from athena_ros.policy.rollout import run_adapter_rollout, run_rollout

    run = run_adapter_rollout if _worker.get("adapter") else run_rollout
    r = run(_worker["policy"], _worker["sim"], task, seed, _worker["execute"])
    result = {"task": task, "seed": seed, "success": r.success, "ever_succeeded": r.ever_succeeded}
    if _worker["save_dir"] is not None:
        save = Path(_worker["save_dir"])
        obs = r.observations
        path = write_episode(
            save.parent,
            save.name,
            f"rollout-{task}-{index:04d}",
            kind=KIND_ROLLOUT,
            task=task,
            qpos=[o.qpos for o in obs],
            qvel=[o.qvel for o in obs],
            object_pose=[o.object_pose for o in obs],
            actions=r.actions,
            timestamps_ns=[round(o.time * 1e9) for o in obs],
            ground_truth={
                "seed": seed,
                "checkpoint": _worker["checkpoint"],
                "adapter": _worker.get("adapter") or "",
                "ever_succeeded": r.ever_succeeded,
            },
            success=r.success,
        )
        result["episode"] = str(path)
    return result


def _run_batch(task: str, seeds: list[int]) -> list[dict[str, Any]]:
    from athena_ros.policy.rollout import run_rollouts_batched
    from athena_ros.sim import AlohaSim

    sims = _worker["sims"]
    sims.extend(AlohaSim(render=False) for _ in range(len(seeds) - len(sims)))
    outcomes = run_rollouts_batched(_worker["policy"], sims, task, seeds, _worker["execute"])
    return [{"task": task, "seed": s, "success": ok, "ever_succeeded": ever}
            for s, (ok, ever) in zip(seeds, outcomes, strict=True)]


def _checkpoint_execute(checkpoint: Path | str) -> int:
    """The execution horizon stored in the checkpoint's config."""
    from athena_ros.policy.checkpoint import read_config

    return int(read_config(checkpoint)["policy"]["execute"])


def evaluate(
    checkpoint: Path | str,
    tasks: Sequence[str],
    episodes: int,
    seed: int = EVAL_SEED,
    workers: int = 2,
    save_rollouts: Path | str | None = None,
    progress: bool = True,
    execute: int | None = None,
    batch: int = 1,
    adapter: str | None = None,
    loader: Callable[..., Any] | None = None,
) -> dict[str, Any]:
    """Run ``episodes`` rollouts per task; return per-task and mean success as a JSON dict.

    ``execute`` overrides the checkpoint's execution horizon. ``batch`` > 1 runs that many
    episodes of a task in lockstep (not with ``save_rollouts``). ``adapter``: a plug-in
    (``package.module:factory`` or an entry point) whose ``act`` runs the policy of
    ``checkpoint`` instead of ours, made by ``loader(adapter, checkpoint)``
    (:func:`athena_ros.influence.plugins.load_actor`, picklable: every worker loads it); it is
    loaded here first, so a plug-in that cannot act is refused before any rollout.
    """
    if batch > 1 and save_rollouts is not None:
        raise ValueError("batched evaluation does not save rollouts; use batch=1")
    if adapter and batch > 1:
        raise ValueError("a plug-in policy runs its episodes one by one; use batch=1")
    if adapter and loader is None:
        raise ValueError("evaluating a plug-in policy needs its loader")
    actor = loader(adapter, checkpoint) if adapter else None
    if batch > 1:
        jobs = [(_run_batch, task, [seed + i for i in range(k, min(k + batch, episodes))])
                for task in tasks for k in range(0, episodes, batch)]
    else:
        jobs = [(_run_one, task, seed + i, i) for task in tasks for i in range(episodes)]
    init = (str(checkpoint), None if save_rollouts is None else str(save_rollouts), 1, execute,
            adapter, loader)
    results: list[dict[str, Any]] = []
    bar = P.bar(total=len(tasks) * episodes, desc="eval", disable=not progress)

    def collect(result: dict[str, Any] | list[dict[str, Any]]) -> None:
        rows = result if isinstance(result, list) else [result]
        results.extend(rows)
        bar.update(len(rows))

    if workers <= 1:
        _init_worker(*init)
        for fn, *job in jobs:
            collect(fn(*job))
    else:
        ctx = mp.get_context("spawn")
        with ProcessPoolExecutor(
            workers, mp_context=ctx, initializer=_init_worker, initargs=init
        ) as pool:
            for fut in as_completed([pool.submit(*job) for job in jobs]):
                collect(fut.result())
    bar.close()
    per_task: dict[str, Any] = {}
    for task in tasks:
        rows = sorted((r for r in results if r["task"] == task), key=lambda r: r["seed"])
        k = sum(r["success"] for r in rows)
        lo, hi = wilson_interval(k, len(rows))
        per_task[task] = {
            "episodes": len(rows),
            "successes": k,
            "success_rate": k / len(rows) if rows else 0.0,
            "wilson95": [lo, hi],
            "ever_succeeded": sum(r["ever_succeeded"] for r in rows),
            "failed_seeds": [r["seed"] for r in rows if not r["success"]],
        }
    rates = [v["success_rate"] for v in per_task.values()]
    return {
        "checkpoint": str(checkpoint),
        "episodes_per_task": episodes,
        "seed": seed,
        "execute": execute or (getattr(actor, "execute", None) if adapter
                               else _checkpoint_execute(checkpoint)),
        "adapter": adapter or "",
        "tasks": per_task,
        "mean_success": sum(rates) / len(rates) if rates else 0.0,
        "rollouts": None if save_rollouts is None else str(save_rollouts),
    }
