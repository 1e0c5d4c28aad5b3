"""A worker process's lifetime tied to its parent's."""

from __future__ import annotations

import multiprocessing as mp
import os


def die_with_parent() -> None:
    """Linux: the kernel sends this process SIGTERM when its parent exits, so a killed benchmark
    or evaluation leaves no worker training, rolling out or writing into its work directory
    (where a resumed run would then do the same work twice at once). Elsewhere a no-op: the
    worker finishes its task on its own. The kernel watches the thread that started the
    worker, so a pool must live in the thread that creates it (a ``with`` block does)."""
    import ctypes
    import signal

    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    parent = mp.parent_process()
    if parent is not None and os.getppid() != parent.pid:  # it died before the call
        os._exit(1)
