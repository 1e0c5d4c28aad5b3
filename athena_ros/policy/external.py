"""Handing the retained demos to the user's own trainer (the finetuner's ``trainer``).

A trainer is either

- a command line, split like a shell does (no shell runs it), in which ``{retained}`` is the
  path of the retained list (JSON, :func:`retained_document`), ``{out}`` the checkpoint
  directory it must write and ``{dataset}`` the dataset directory; without ``{retained}`` the
  list's path is appended as the last argument; or
- ``package.module:function``, called as ``function(retained: dict, out: Path)``; it returns
  the checkpoint path, or None for ``out``.

Either way the checkpoint it wrote is what the finetuner announces on
``/athena/policy_updates``; ``config.json`` beside it, when it is one of ours, gives the steps
and the loss.
"""

from __future__ import annotations

import importlib
import json
import math
import os
import shlex
import subprocess
from pathlib import Path
from typing import Any

RETAINED_JSON = "retained.json"


class TrainerError(RuntimeError):
    """A trainer that could not run or did not write its checkpoint."""


def is_callable_spec(trainer: str) -> bool:
    """``module:function`` (no spaces, no placeholders) rather than a command line."""
    return ":" in trainer and not any(c.isspace() for c in trainer) and "{" not in trainer


def retained_document(dataset_dir: Path, kept: list[str], out: Path,
                      extra: dict[str, Any]) -> dict[str, Any]:
    """What a trainer is told: the dataset, the kept ids, where the checkpoint goes, and
    ``extra`` (the curation method and ratio, the training request, the mapping)."""
    return {"dataset_dir": str(Path(dataset_dir).resolve()), "kept": sorted(kept),
            "out": str(Path(out).resolve()), **extra}


def run_trainer(trainer: str, document: dict[str, Any], work: Path,
                timeout_s: float | None = None) -> Path:
    """Run ``trainer`` on ``document`` (written to ``work/retained.json``); the checkpoint it
    wrote. Raises :class:`TrainerError` naming what failed."""
    out = Path(document["out"])
    work.mkdir(parents=True, exist_ok=True)
    listing = work / RETAINED_JSON
    listing.write_text(json.dumps(document, indent=2, sort_keys=True), encoding="utf8")
    if is_callable_spec(trainer):
        result = _call(trainer, document, out)
    else:
        result = _command(trainer, listing, out, Path(document["dataset_dir"]), timeout_s)
    if not result.exists():
        raise TrainerError(f"trainer {trainer!r} finished but wrote no checkpoint at {result}")
    return result


def _call(trainer: str, document: dict[str, Any], out: Path) -> Path:
    module, _, name = trainer.partition(":")
    try:
        function = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as exc:
        raise TrainerError(f"trainer {trainer!r}: cannot import it: {exc}") from exc
    try:
        result = function(document, out)
    except Exception as exc:  # the user's code: any failure is the trainer's
        raise TrainerError(f"trainer {trainer!r} failed: {exc!r}") from exc
    return out if result is None else Path(result)


def _command(trainer: str, listing: Path, out: Path, dataset: Path,
             timeout_s: float | None) -> Path:
    try:
        words = shlex.split(trainer)
    except ValueError as exc:
        raise TrainerError(f"trainer {trainer!r}: {exc}") from exc
    if not words:
        raise TrainerError("trainer is an empty command")
    values = {"{retained}": str(listing), "{out}": str(out), "{dataset}": str(dataset)}
    args = []
    for word in words:  # plain replacement: other braces (a script's own) stay as they are
        for placeholder, value in values.items():
            word = word.replace(placeholder, value)
        args.append(word)
    if not any("{retained}" in w for w in words):
        args.append(str(listing))
    try:
        proc = subprocess.run(args, capture_output=True, text=True, timeout=timeout_s,
                              env=dict(os.environ))
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise TrainerError(f"trainer {args[0]!r}: {exc}") from exc
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip()[-500:]
        raise TrainerError(f"trainer {args[0]!r} exited {proc.returncode}: {tail}")
    return out


def checkpoint_summary(checkpoint: Path) -> tuple[int, float]:
    """(steps, final loss) from the checkpoint's config.json when it has one, else (0, nan)."""
    try:
        config = json.loads((Path(checkpoint) / "config.json").read_text(encoding="utf8"))
        return int(config.get("step", 0)), float(config.get("loss_ema", math.nan))
    except (OSError, ValueError, TypeError, AttributeError):
        return 0, math.nan
