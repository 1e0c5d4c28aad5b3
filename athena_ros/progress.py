"""Progress bars on the long stages (reading episodes, featurizing, training, evaluating),
with one switch for all of them.

Bars are tqdm's, on stderr. ``athena-ros VERB --no-progress`` turns them off for that command,
the nodes turn them off for good (a node reports through its logger and ``/diagnostics``),
and ``ATHENA_NO_PROGRESS=1`` in the environment starts with them off. When stderr is not a
terminal (a log file, a pipe, CI) a bar redraws at most every 30 s, so logs stay readable.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterable
from typing import Any

#: Whether bars are on unless a command or a node says otherwise.
DEFAULT = os.environ.get("ATHENA_NO_PROGRESS", "") in ("", "0")
_enabled = DEFAULT


def enable(flag: bool) -> None:
    """Turn every later progress bar on or off."""
    global _enabled
    _enabled = bool(flag)


def enabled() -> bool:
    return _enabled


def bar(iterable: Iterable[Any] | None = None, **kwargs: Any) -> Any:
    """A tqdm bar over ``iterable``, off when the switch is off or ``disable`` says so."""
    from tqdm import tqdm

    kwargs["disable"] = bool(kwargs.get("disable")) or not _enabled
    kwargs.setdefault("dynamic_ncols", True)
    if not getattr(sys.stderr, "isatty", lambda: False)():
        kwargs.setdefault("mininterval", 30.0)
    return tqdm(iterable, **kwargs)
