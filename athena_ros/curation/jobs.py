"""A bounded queue of curation requests and a worker process per job that can be cancelled.

The curator node answers every request at once: queued (its id and place), or refused with a
reason (malformed, or ``busy: N queued`` when the queue is full). One job runs at a time, in a
child process (:func:`run_in_child`, multiprocessing ``spawn``): cancelling it, or shutting the
node down, ends the process group at once (torchrun ranks included), its memory goes back to
the system with it, and the node, which only waits, keeps serving and publishing diagnostics.
A cancelled or killed job returns nothing; its report is never written (the node writes the
report from the outcome the child returned).
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing
import os
import signal
import sys
import threading
import traceback
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from athena_ros.curation.usable import CurationError

_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


class Cancelled(Exception):
    """The job was cancelled (or the node is shutting down) before it finished."""


class Busy(Exception):
    """The queue is full; the message is the reason given to the client."""


@dataclass
class Job:
    """One accepted request: its id and what to run (``fn(*args, **kwargs)`` in a child)."""

    request_id: str
    what: str  # for logs and diagnostics, e.g. "sim_demo (athena, ratio 0.25)"
    payload: dict[str, Any] = field(default_factory=dict)
    cancel: threading.Event = field(default_factory=threading.Event)
    pid: int = 0  # of the worker process while it runs


class JobQueue:
    """At most ``max_queued`` waiting jobs plus the one running; thread-safe."""

    def __init__(self, max_queued: int) -> None:
        if max_queued < 0:
            raise ValueError(f"max_queued must be >= 0, got {max_queued}")
        self.max_queued = max_queued
        self._waiting: deque[Job] = deque()
        self.running: Job | None = None
        self._cv = threading.Condition()
        self._closed = False

    def submit(self, job: Job) -> int:
        """Queue ``job``; its place (0: it runs next, nothing else waits). :class:`Busy` when
        ``max_queued`` jobs already wait (or the queue is closed)."""
        with self._cv:
            if self._closed:
                raise Busy("shutting down")
            if len(self._waiting) >= self.max_queued and (self.running or self._waiting):
                raise Busy(f"busy: {len(self._waiting)} queued (at most {self.max_queued}) "
                           f"and {self.running.request_id if self.running else 'one'} running; "
                           "try again later")
            self._waiting.append(job)
            self._cv.notify_all()
            return len(self._waiting) - 1

    def take(self, timeout: float) -> Job | None:
        """The next job, now running; None after ``timeout`` s or once closed."""
        with self._cv:
            self.running = None
            self._cv.wait_for(lambda: self._waiting or self._closed, timeout)
            if self._closed or not self._waiting:
                return None
            self.running = self._waiting.popleft()
            return self.running

    def cancel(self, request_id: str) -> str | None:
        """Cancel the job ``request_id`` (empty: the running one): ``"queued"`` (dropped) or
        ``"running"`` (its process is being ended); None if there is no such job."""
        with self._cv:
            running = self.running
            if running is not None and request_id in ("", running.request_id):
                running.cancel.set()
                return "running"
            for job in self._waiting:
                if job.request_id == request_id:
                    self._waiting.remove(job)
                    job.cancel.set()
                    return "queued"
            return None

    def close(self) -> list[Job]:
        """Refuse new jobs, cancel the running one; returns the waiting jobs (dropped)."""
        with self._cv:
            self._closed = True
            dropped = list(self._waiting)
            self._waiting.clear()
            if self.running is not None:
                self.running.cancel.set()
            self._cv.notify_all()
            return dropped

    @property
    def closed(self) -> bool:
        return self._closed

    def __len__(self) -> int:
        with self._cv:
            return len(self._waiting)


def _child(conn, fn: Callable[..., Any], args: tuple, kwargs: dict, threads: int) -> None:
    """The worker process: its own process group (so that ending it ends torchrun's ranks
    too), SIGKILL when the node dies, ``threads`` torch threads; sends back the result or the
    error."""
    os.setpgrp()
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL))
    os.environ["OMP_NUM_THREADS"] = str(max(1, threads))  # for a torch imported from here on
    if "torch" in sys.modules:  # imported with fn (the curation module) before this ran
        sys.modules["torch"].set_num_threads(max(1, threads))
    try:
        conn.send(("ok", fn(*args, **kwargs)))
    except (CurationError, ValueError, OSError, RuntimeError) as exc:
        conn.send(("error", f"{exc}"))
    except Exception:  # noqa: BLE001 - a bug: the node reports it, with where it happened
        conn.send(("error", traceback.format_exc(limit=4)))
    finally:
        conn.close()


def _end(proc: multiprocessing.process.BaseProcess, grace_s: float = 3.0) -> None:
    """End the worker and its process group: SIGTERM, then SIGKILL after ``grace_s`` (the
    worker itself too: it may not have made its group yet)."""
    for sig, wait in ((signal.SIGTERM, grace_s), (signal.SIGKILL, 10.0)):
        for kill in (os.killpg, os.kill):
            with contextlib.suppress(ProcessLookupError, PermissionError):
                kill(proc.pid, sig)
        proc.join(wait)
        if proc.exitcode is not None:
            return


def run_in_child(job: Job, fn: Callable[..., Any], *args: Any, threads: int = 1,
                 **kwargs: Any) -> Any:
    """``fn(*args, **kwargs)`` in a spawned process; its return value (picklable), a
    :class:`CurationError` with the child's error, or :class:`Cancelled` once ``job.cancel``
    is set (the process group is ended within seconds)."""
    ctx = multiprocessing.get_context("spawn")
    receive, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child, args=(send, fn, args, kwargs, threads), daemon=True)
    proc.start()
    send.close()
    job.pid = proc.pid
    try:
        while not receive.poll(0.1):
            if job.cancel.is_set():
                _end(proc)
                raise Cancelled(f"{job.request_id} cancelled")
            if not proc.is_alive() and not receive.poll(0.5):
                raise CurationError(f"the curation process ended without a result (exit "
                                    f"{proc.exitcode})")
        try:
            status, value = receive.recv()
        except EOFError:
            raise CurationError(f"the curation process ended without a result (exit "
                                f"{proc.exitcode})") from None
        if job.cancel.is_set():
            raise Cancelled(f"{job.request_id} cancelled")
        if status != "ok":
            raise CurationError(value)
        return value
    finally:
        receive.close()
        if proc.is_alive():
            proc.join(5.0)
        if proc.is_alive():
            _end(proc, grace_s=0.5)
        job.pid = 0

