"""The curator's bounded queue and cancellable worker process (athena_ros.curation.jobs), on
real processes: a result comes back, an error is named, a cancel ends the process group
within seconds, a full queue refuses with the reason."""

from __future__ import annotations

import os
import threading
import time

import pytest

from athena_ros.curation.jobs import Busy, Cancelled, Job, JobQueue, run_in_child
from athena_ros.curation.usable import CurationError


def test_the_child_returns_its_result_and_names_its_error() -> None:
    job = Job("a", "pid")
    pid = run_in_child(job, os.getpid)
    assert pid != os.getpid() and job.pid == 0
    with pytest.raises(CurationError, match="invalid literal"):
        run_in_child(Job("b", "int"), int, "not a number")


def test_a_cancel_ends_the_running_process_within_seconds() -> None:
    job = Job("c", "sleep")
    threading.Timer(1.0, job.cancel.set).start()
    pids: list[int] = []
    threading.Timer(0.8, lambda: pids.append(job.pid)).start()
    began = time.monotonic()
    with pytest.raises(Cancelled):
        run_in_child(job, time.sleep, 60)
    assert time.monotonic() - began < 10
    assert pids and pids[0] > 0
    with pytest.raises(ProcessLookupError):  # gone, reaped: no orphan left running
        os.kill(pids[0], 0)


def test_the_queue_is_bounded_and_cancels_by_id() -> None:
    queue = JobQueue(max_queued=2)
    assert queue.submit(Job("r", "x")) == 0
    assert queue.take(0.1).request_id == "r"  # running
    assert [queue.submit(Job(i, "x")) for i in ("q1", "q2")] == [0, 1]
    with pytest.raises(Busy, match=r"^busy: 2 queued"):
        queue.submit(Job("q3", "x"))
    assert queue.cancel("q1") == "queued" and len(queue) == 1
    assert queue.cancel("nope") is None
    assert queue.cancel("") == "running" and queue.running.cancel.is_set()
    assert queue.take(0.1).request_id == "q2"
    assert [j.request_id for j in queue.close()] == [] and queue.take(0.1) is None
    with pytest.raises(Busy, match="shutting down"):
        queue.submit(Job("late", "x"))
