"""What one round of the loop did (:func:`summary`, printed by ``athena-ros loop``): demos kept,
the scripted defects of the removed ones, success before and after with a paired interval."""

from __future__ import annotations

from pathlib import Path
from typing import Any


def tally(outcomes: dict[str, list[bool]]) -> dict[str, str]:
    """``"successes/rollouts"`` per task."""
    return {t: f"{sum(v)}/{len(v)}" for t, v in outcomes.items()}


def success_change(before: dict[str, list[bool]], after: dict[str, list[bool]]) -> str:
    """Pooled successes before -> after, the change in points and its paired 95% interval
    (Newcombe's, over the episodes both rounds ran: rollout k of a task on the same seed)."""
    from athena_ros.policy.evaluate import paired_difference_interval

    # a task's rollouts beyond the shorter round have no pair
    pairs = [pair for task in before
             for pair in zip(before[task], after.get(task, []), strict=False)]
    k1, k2, n = sum(b for b, _ in pairs), sum(a for _, a in pairs), len(pairs)
    if not n:
        return "no rollout ran in both rounds"
    lo, hi = paired_difference_interval([b for b, _ in pairs], [a for _, a in pairs])
    return (f"{k1}/{n} -> {k2}/{n}: {100 * (k2 - k1) / n:+.1f} points, paired 95% interval "
            f"[{100 * lo:+.1f}, {100 * hi:+.1f}]")


def summary(cfg: Any, defects: dict[str, str], checkpoint: Path, result: Any, update: Any,
            before: dict[str, list[bool]], after: dict[str, list[bool]]) -> dict:
    """What the round did: demos kept per task, the scripted defects of the removed demos
    (ground truth the curator never sees), success before and after, where things are."""
    removed = {d.episode_id for d in result.demos if not d.kept}
    by_defect: dict[str, list[int]] = {}
    for episode_id, defect in defects.items():
        counts = by_defect.setdefault(defect, [0, 0])
        counts[0] += episode_id in removed
        counts[1] += 1
    return {
        "dataset": str(cfg.bag_root / cfg.dataset),
        "mix": Path(cfg.mix).name if cfg.mix else "sim_tasks.yaml",
        "method": result.method, "ratio": result.ratio,
        "kept_per_task": {t.task: f"{t.kept}/{t.total}" for t in result.tasks},
        "removed_per_defect": {d: f"{r}/{n}" for d, (r, n) in sorted(by_defect.items())},
        "success_before": tally(before), "success_after": tally(after),
        "success_change": success_change(before, after),
        "initial_checkpoint": str(checkpoint), "curated_checkpoint": update.checkpoint_path,
        "report": str(cfg.bag_root / f"{cfg.dataset}_report"), "logs": str(cfg.log_dir),
    }
