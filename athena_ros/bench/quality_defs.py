"""Names shared by the ``bench quality`` modules: methods, defects, seeds and file tags."""

from __future__ import annotations

from athena_ros.curation.methods import names as _method_names

HEADING = "Curation quality in simulation"
METHODS = _method_names()  # every registered method (athena_ros.curation.methods)
#: The defects whose demos cost the policy success: leave-one-defect-out training on dev seed
#: 100 at execute 20 (RESULTS.md): without jitter 44% vs 33% with all demos; without sloppy
#: 25% and without mode_mix 34% (those demos help or do not matter); hesitation is longer.
HARMFUL = ("jitter",)
DEFECT_ORDER = ("clean", "jitter", "hesitation", "sloppy", "mode_mix", "blind", "drop")
ROLLOUT_SEED_BASE = 500_000  # curation rollouts: far from eval seeds 0.. and demo seeds 1e6..
EVAL_SEED = 0  # every policy is evaluated on the same episodes (paired comparison)
EVAL_BATCH = 25  # evaluation episodes of a task run in lockstep, chunks sampled in one batch
ALL_TASKS = ("lift_right", "lift_left", "transfer_cube", "place_on_target")
DEV_SEEDS = (100, 101, 102)  # for choosing settings; evaluation seeds are 0..5


def harmful_of(s: dict) -> tuple[str, ...]:
    """The defect names a run counts as harmful: its ``--harmful``, else :data:`HARMFUL`."""
    return tuple(s.get("harmful") or HARMFUL)


def defect_order(names: object) -> list[str]:
    """The defect names found, the simulator's in :data:`DEFECT_ORDER` first, others sorted."""
    found = set(names)  # type: ignore[call-overload]
    return [d for d in DEFECT_ORDER if d in found] + sorted(found - set(DEFECT_ORDER))


def tag(method: str, rho: float) -> str:
    """File stem of one curated subset, e.g. ``athena_0.5``."""
    return f"{method}_{rho:g}"
