"""The last K checkpoints of one training run, for checkpoint ensembles (TracIn / TRAK style).

With ``TrainConfig.keep_checkpoints`` = K > 1 every checkpoint that training writes (each
``checkpoint_every`` steps and at the end) is also copied to ``<out>/history/step_NNNNNN``
(weights and config: a loadable checkpoint directory, without the resume state) and only the
newest K copies are kept; the last copy holds the same weights as ``<out>`` itself.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from athena_ros.policy.checkpoint import CONFIG, WEIGHTS

HISTORY = "history"


def _step_dir(out: Path, step: int) -> Path:
    return out / HISTORY / f"step_{step:06d}"


def keep_history(out: Path | str, step: int, keep: int) -> Path:
    """Copy the checkpoint just written in ``out`` (at ``step``) into the history and remove
    all but the newest ``keep`` copies; returns the copy."""
    out = Path(out)
    dst = _step_dir(out, step)
    tmp = dst.with_name(f".{dst.name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for name in (WEIGHTS, CONFIG):
        shutil.copy2(out / name, tmp / name)
    shutil.rmtree(dst, ignore_errors=True)
    os.replace(tmp, dst)
    for old in history(out)[:-keep]:
        shutil.rmtree(old)
    return dst


def history(out: Path | str, last: int | None = None) -> list[Path]:
    """The kept checkpoint copies of ``out``, oldest first (the newest ``last`` of them)."""
    root = Path(out) / HISTORY
    dirs = sorted(p for p in root.glob("step_*") if p.is_dir() and (p / WEIGHTS).exists()
                  ) if root.is_dir() else []
    return dirs if last is None else dirs[-last:]
