"""Cheap ensembles from one base: K short fine-tunes (or last-layers heads) from the same start.

Influence scores of policies trained from scratch on the same demos barely agree across
training seeds (RESULTS.md, ``bench decompose``); an ensemble over seeds helps, but K policies
from scratch cost K full trainings. From a pretrained base each member is a short fine-tune,
and with ``TrainConfig.trainable`` (e.g. ``blocks.2.*``, ``out.*``) only its last layers train
(arXiv 2405.17293: such ensembles match independent ones for far less training).

:func:`train_members` trains member 1 into ``out`` and member k (training seed ``seed + k -
1``) into ``out/members/seed<seed + k - 1>``, and writes ``out/ensemble.yaml``, a partial
influence config (``ensemble.policies``) that ``curate --config`` overlays on the shipped one:
the members' scores are standardized within each task and averaged as ``influence.ensemble``
already does for seed ensembles.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml

log = logging.getLogger(__name__)

ENSEMBLE_YAML = "ensemble.yaml"
MEMBERS = "members"


def member_paths(out: Path | str, seed: int, members: int) -> list[Path]:
    """Where the ``members`` checkpoints go: ``out`` first, then ``out/members/seed<N>``."""
    out = Path(out)
    return [out] + [out / MEMBERS / f"seed{seed + k}" for k in range(1, members)]


def train_members(episodes: Sequence[Any], out: Path | str, policy_cfg: Any, train_cfg: Any,
                  members: int, init: Path | None = None, resume: bool = False,
                  progress: bool = True, meta: dict | None = None,
                  kept: dict[str, Any] | None = None) -> list[Path]:
    """Train ``members`` policies from the same start, one training seed each; the member
    checkpoints, ``out`` first, and ``out/ensemble.yaml`` naming the others. ``meta`` and
    ``kept`` (the frames to train on) go to every member's :func:`train_policy`."""
    from athena_ros.policy.train import train_policy

    if members < 1:
        raise ValueError(f"members must be >= 1, got {members}")
    paths = member_paths(out, train_cfg.seed, members)
    for k, path in enumerate(paths):
        log.info("ensemble member %d of %d: seed %d -> %s", k + 1, members, train_cfg.seed + k,
                 path)
        train_policy(episodes, path, policy_cfg,
                     dataclasses.replace(train_cfg, seed=train_cfg.seed + k),
                     resume=resume, progress=progress, init=init, meta=meta, kept=kept)
    if members > 1:
        text = yaml.safe_dump({"ensemble": {"policies": [str(p.resolve()) for p in paths[1:]]}})
        (Path(out) / ENSEMBLE_YAML).write_text(
            f"# {members} members from one start ({init or 'scratch'}): curate --config this "
            "file (it overlays config/influence.yaml)\n" + text, encoding="utf8")
    return paths
