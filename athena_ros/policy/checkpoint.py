"""Checkpoints: a directory with ``weights.pt`` (state_dict, normalization included),
``config.json`` (policy + training config with the observation spec, provenance) and
``train_state.pt`` (to resume).

Everything loads with ``torch.load(..., weights_only=True)``; files are written through a
temporary name and ``os.replace`` so a crash never leaves a half-written checkpoint.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from athena_ros.episodes.observation import ObservationSpec
from athena_ros.policy.config import PolicyConfig
from athena_ros.policy.model import FlowMatchingPolicy

log = logging.getLogger(__name__)

WEIGHTS = "weights.pt"
CONFIG = "config.json"
TRAIN_STATE = "train_state.pt"
FORMAT = "athena_ros.policy/1"


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be loaded; the message names the file."""


def _replace_write(path: Path, write) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    write(tmp)
    os.replace(tmp, path)


def save_checkpoint(
    directory: Path | str,
    model: FlowMatchingPolicy,
    meta: dict[str, Any],
    train_state: dict[str, Any] | None = None,
) -> Path:
    """Write weights, config (``policy`` + ``meta``) and optionally the resume state."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    _replace_write(directory / WEIGHTS, lambda p: torch.save(model.state_dict(), p))
    if train_state is not None:
        _replace_write(directory / TRAIN_STATE, lambda p: torch.save(train_state, p))
    config = {"format": FORMAT, "policy": model.config.to_dict(), **meta}
    text = json.dumps(config, indent=2, sort_keys=True)
    _replace_write(directory / CONFIG, lambda p: p.write_text(text, encoding="utf8"))
    return directory


def read_config(directory: Path | str) -> dict[str, Any]:
    """The checkpoint's config.json."""
    path = Path(directory) / CONFIG
    try:
        config = json.loads(path.read_text(encoding="utf8"))
        if config.get("format") != FORMAT:
            raise CheckpointError(f"{path}: format {config.get('format')!r}, expected {FORMAT}")
        return config
    except (OSError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{path}: cannot read checkpoint config: {exc}") from exc


def read_policy_config(directory: Path | str) -> PolicyConfig:
    """The policy config (architecture and observation spec) of the checkpoint's config.json."""
    directory = Path(directory)
    try:
        return PolicyConfig.from_dict(read_config(directory)["policy"])
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{directory / CONFIG}: invalid policy config: {exc}") from exc


def read_spec(directory: Path | str) -> ObservationSpec:
    """The observation spec the checkpoint's policy was trained with (config.json)."""
    return read_policy_config(directory).observation


def load_policy(directory: Path | str) -> FlowMatchingPolicy:
    """Build the policy from config.json and load weights.pt (eval mode, CPU)."""
    directory = Path(directory)
    try:
        model = FlowMatchingPolicy(read_policy_config(directory))
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{directory / CONFIG}: invalid policy config: {exc}") from exc
    load_weights(model, directory / WEIGHTS)
    return model.eval()


def load_weights(model: FlowMatchingPolicy, path: Path) -> None:
    """Load a state_dict into ``model``; shape or key mismatches raise naming ``path``."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # missing, truncated or not a torch file
        raise CheckpointError(f"{path}: cannot load weights: {exc}") from exc
    if problems := _mismatches(model, state):
        raise CheckpointError(
            f"{path}: weights do not fit the policy of {path.parent / CONFIG}: "
            + "; ".join(problems[:3])
            + (f"; and {len(problems) - 3} more" if len(problems) > 3 else "")
        )
    model.load_state_dict(state)
    log.info("loaded policy weights %s", path)


def _mismatches(model: FlowMatchingPolicy, state: Any) -> list[str]:
    """Human-readable differences between ``state`` and the model's state_dict."""
    if not isinstance(state, dict):
        return [f"expected a state_dict, got {type(state).__name__}"]
    expected = model.state_dict()
    problems = [f"missing {k}" for k in expected if k not in state]
    problems += [f"unexpected {k}" for k in state if k not in expected]
    problems += [
        f"size mismatch for {k}: {tuple(state[k].shape)} in file, {tuple(v.shape)} expected"
        for k, v in expected.items()
        if k in state and getattr(state[k], "shape", None) != v.shape
    ]
    return problems


def load_train_state(directory: Path | str) -> dict[str, Any] | None:
    """The resume state, or None if the checkpoint has none."""
    path = Path(directory) / TRAIN_STATE
    if not path.exists():
        return None
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise CheckpointError(f"{path}: cannot load training state: {exc}") from exc


def weights_digest(directory: Path | str) -> str:
    """SHA-256 (hex) of the checkpoint's ``weights.pt``: a base's checksum."""
    return hashlib.sha256((Path(directory) / WEIGHTS).read_bytes()).hexdigest()


def lineage_of(init: Path | str | None) -> Callable[[int], dict[str, Any]]:
    """``steps -> lineage`` of a checkpoint trained ``steps`` steps from ``init``: ``base`` (the
    id of the pretrained base it descends from, None from scratch), ``steps_from_base`` (all
    steps since that base, over a chain of fine-tunes), ``init`` (the start checkpoint, its
    weights' SHA-256 prefix and its step). A base (``meta["base"]``) is its own lineage's
    root."""
    if init is None:
        return lambda steps: {"base": None, "steps_from_base": None, "init": "scratch"}
    parent = read_config(init)
    if "base" in parent:  # a base built by athena_ros.policy.base
        base, before = parent["base"]["id"], 0
    else:
        inherited = parent.get("lineage") or {}
        base, before = inherited.get("base"), inherited.get("steps_from_base")
    start = {"path": str(Path(init).resolve()), "weights": weights_digest(init)[:16],
             "step": parent.get("step")}

    def lineage(steps: int) -> dict[str, Any]:
        return {"base": base, "steps_from_base": None if before is None else before + steps,
                "init": start}

    return lineage
