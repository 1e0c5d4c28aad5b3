"""The loop's two trainings: the initial policy on every demo, and the finetuner's parameters
for the curated one, both from one :class:`~athena_ros.policy.request.TrainRequest`
(:meth:`athena_ros.nodes.loop.LoopConfig.train_request`) and the same start: scratch, or the
pretrained base (built first when it is not cached; the loop says so and what it cost).
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any


def train_initial(cfg: Any, checkpoint: Path, say: Callable[[str], None]
                  ) -> tuple[Path, Path | None]:
    """Train the initial policy into ``checkpoint``; (the checkpoint, the start point it was
    fine-tuned from or None). With ``cfg.trainer`` the plug-in policy's own trainer gets every
    demo instead."""
    if cfg.trainer:  # the plug-in policy's own training, handed every demo
        from athena_ros.episodes import list_episodes
        from athena_ros.policy.external import retained_document, run_trainer

        data = cfg.bag_root / cfg.dataset
        demos = [i.episode_id for i in list_episodes(data) if i.kind == "demo"]
        shutil.rmtree(checkpoint, ignore_errors=True)
        return run_trainer(cfg.trainer, retained_document(
            data, demos, checkpoint, {"initial": True}), cfg.bag_root / "initial"), None
    if cfg.adapter:
        raise ValueError("loop --adapter needs --trainer: the plug-in policy's own training")
    from athena_ros.episodes import load_episodes
    from athena_ros.policy.base import resolve_init
    from athena_ros.policy.checkpoint import read_spec
    from athena_ros.policy.train import train_policy

    req, spec = cfg.train_request(), cfg.spec()
    # a base that is not cached is built first; the loop says so and what it cost
    start = resolve_init(req.init, cfg.cache_dir, progress=False,
                         say=lambda text: say(f"[loop] {text}"))
    if start is not None and read_spec(start) != spec:
        raise ValueError(f"{start} observes {read_spec(start).describe()}, the loop "
                         f"{spec.describe()}: choose another base or --init scratch")
    episodes, _ = load_episodes(cfg.bag_root / cfg.dataset, kind="demo", spec=spec)
    say(f"[loop] training the initial policy on all {len(episodes)} demos "
        f"({req.steps} steps from {start or 'scratch'}, observing {spec.describe()})")
    shutil.rmtree(checkpoint, ignore_errors=True)
    train_policy(episodes, checkpoint, req.policy_config(spec), req.train_config(), init=start)
    return checkpoint, start


def finetuner_parameters(cfg: Any, checkpoint: Path, start: Path | None) -> dict[str, Any]:
    """The finetuner's parameters: the curated policy's training request (its start resolved
    to the initial one's, ``start``), where it writes, what it warm-starts (``checkpoint``)."""
    values = cfg.train_request(curated=True).node_values()
    if values["init"] == cfg.init and start is not None:
        values["init"] = str(start)  # the very base the initial policy used
    values |= {"checkpoint_root": str(cfg.bag_root / "checkpoints"),
               "base_checkpoint": str(checkpoint), "bag_root": str(cfg.bag_root),
               "cache_dir": str(cfg.cache_dir or "")}
    # "" is every such parameter's default, and `-p name:=` cannot say it
    return {k: v for k, v in values.items() if v != ""}
