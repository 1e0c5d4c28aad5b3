"""Crash-safe files: atomic replacement, kernel-released locks and deterministic kill points.

Shared by the label and sidecar writers, the feature store and the curation report.

- :func:`write_atomic` writes a temporary file in the target's directory, named after the
  target, the writer's pid and a random token (two writers never share one), fsyncs it,
  ``os.replace`` s it over the target and fsyncs the directory: a reader, or a rerun after a
  SIGKILL or a power loss, sees the old file or the new one, never a partial one.
- :func:`locked` is an exclusive ``fcntl.flock`` on a lock file. The kernel releases it when
  the holder's file descriptor closes, a SIGKILL included, so a dead process never leaves a
  lock behind; the (empty) lock file stays and is reused.
- :func:`clean_temporaries` removes the temporaries of writers that are dead (their pid is in
  the name); a live writer's are left alone.
- :func:`fault_point` marks a moment of a write. With ``ATHENA_ROS_KILL_AT=[NAME:]K`` in the
  environment the process SIGKILLs itself at the K-th point hit (of that name; of any name
  without one): the crash tests and ``athena-ros bench faults`` kill at exact moments so.
  ``ATHENA_ROS_FAULT_TRACE=FILE`` appends the name of every point hit to FILE.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import re
import secrets
import signal
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import BinaryIO

KILL_ENV = "ATHENA_ROS_KILL_AT"
TRACE_ENV = "ATHENA_ROS_FAULT_TRACE"
_TMP_RE = re.compile(r"^\..+\.(\d+)\.[0-9a-f]{8}\.tmp$")
_hits: dict[str, int] = {}


def fault_point(name: str) -> None:
    """A moment where a crash is tested; a no-op unless the environment asks (see above)."""
    if trace := os.environ.get(TRACE_ENV):
        with open(trace, "a", encoding="utf8") as fh:
            fh.write(name + "\n")
    spec = os.environ.get(KILL_ENV)
    if not spec:
        return
    point, _, count = spec.rpartition(":")
    if point and name != point:
        return
    _hits[point] = _hits.get(point, 0) + 1
    if _hits[point] == int(count):
        os.kill(os.getpid(), signal.SIGKILL)


def temporary_name(path: Path) -> Path:
    """A temporary beside ``path`` that no other writer uses: ``.<name>.<pid>.<random>.tmp``."""
    return path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")


def write_atomic(path: Path | str, data: str | bytes | Callable[[BinaryIO], None],
                 fault: str | None = None) -> None:
    """Replace ``path`` by ``data`` (text is UTF-8; a callable writes into the open binary
    file) through a unique temporary, fsync and ``os.replace``; the mode of an existing file
    is kept. Any error (a full disk) removes the temporary and leaves ``path`` as it was.
    ``fault`` names the kill points ``<fault>.tmp`` (temporary complete, not yet renamed) and
    ``<fault>`` (renamed)."""
    path = Path(path)
    mode = path.stat().st_mode & 0o7777 if path.exists() else 0o644
    tmp = temporary_name(path)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    try:
        with os.fdopen(fd, "wb") as fh:
            if callable(data):
                data(fh)
            else:
                fh.write(data.encode("utf8") if isinstance(data, str) else data)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, mode)  # the umask may have narrowed it
        if fault:
            fault_point(f"{fault}.tmp")
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    fsync_dir(path.parent)
    if fault:
        fault_point(fault)


def fsync_dir(path: Path) -> None:
    """Make a rename in ``path`` durable (a no-op where directories cannot be opened)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def locked(lock_file: Path | str) -> Iterator[None]:
    """Hold an exclusive ``flock`` on ``lock_file`` (created if missing) for the block; the
    kernel releases it if the process dies."""
    fd = os.open(lock_file, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # closing releases the lock


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def clean_temporaries(directory: Path | str) -> list[Path]:
    """Remove the temporaries left in ``directory`` by writers that died; return them."""
    removed = []
    with contextlib.suppress(FileNotFoundError):
        for p in Path(directory).iterdir():
            m = _TMP_RE.match(p.name)
            if m and not _alive(int(m.group(1))):
                with contextlib.suppress(FileNotFoundError):
                    p.unlink()
                    removed.append(p)
    return removed
