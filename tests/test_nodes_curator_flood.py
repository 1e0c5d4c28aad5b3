"""The curator node (its own process, as `ros2 run` starts it) under a request flood: 50
requests in 10 s, every fifth malformed, each answered within a bound; a bounded queue refuses
the rest with "busy: N queued"; malformed ones are refused and the node stays healthy on
/diagnostics with bounded memory; a queued or running request can be cancelled; a shutdown in
the middle of a job ends it cleanly, its worker process too, with nothing written for it."""

from __future__ import annotations

import hashlib
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from tests.ros_required import require

require("rclpy")

import rclpy  # noqa: E402
from athena_msgs.msg import CurationResult  # noqa: E402
from athena_msgs.srv import CancelCuration, Curate  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402

from athena_ros.bench.flood import flood  # noqa: E402
from athena_ros.episodes import write_episode  # noqa: E402
from athena_ros.nodes.common import LATCHED  # noqa: E402
from tests.nodes_harness import NodeProcess, call, wait_for  # noqa: E402
from tests.rosgraph import ros_context  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.slow]
ANSWER_BOUND_S = 3.0  # every request, malformed or refused or queued, is answered within this
MAX_QUEUED = 3


def _demos(bags: Path, dataset: str, n: int = 6) -> None:
    rng = np.random.default_rng(0)
    for k in range(n):
        write_episode(bags, dataset, f"demo-lift_right-{k:04d}", kind="demo", task="lift_right",
                      qpos=rng.normal(size=(12, 14)) * 0.1, actions=rng.normal(size=(12, 14)) * 0.1)


def _curator_status(diagnostics: list) -> list[DiagnosticStatus]:
    return [s for a in diagnostics for s in a.status if s.name.endswith("/curator")]


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


def _worker_pid(diagnostics: list, request_id: str) -> int:
    """The worker process of the request ``request_id`` while it runs, as diagnostics say."""
    values = [{kv.key: kv.value for kv in s.values} for s in _curator_status(diagnostics)]
    return next((int(v["worker_pid"]) for v in reversed(values)
                 if v.get("running") == request_id and int(v.get("worker_pid", 0))), 0)


def _hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_a_flood_of_requests_is_answered_bounded_and_cancellable(tmp_path: Path) -> None:
    bags = tmp_path / "bags"
    _demos(bags, "flood")
    curator = NodeProcess("curator", tmp_path, {
        "bag_root": str(bags), "dataset": "flood", "method": "random", "checkpoint": "''",
        "curate_on_start": False, "max_queued": MAX_QUEUED})
    try:
        with ros_context() as context:
            node = rclpy.create_node("flood_client", context=context)
            executor = SingleThreadedExecutor(context=context)
            executor.add_node(node)
            diagnostics, results = [], []
            node.create_subscription(DiagnosticArray, "/diagnostics", diagnostics.append, 100)
            node.create_subscription(CurationResult, "/athena/retained_demos", results.append,
                                     LATCHED)
            wait_for(executor, lambda: "curator ready" in curator.output(), "curator ready",
                     120, [curator])
            # One curation first: what a first job loads for good (matplotlib for the report)
            # is not counted as growth under the flood.
            warm = call(node, executor, Curate, "/curator/curate",
                        Curate.Request(dataset="flood", method="random", ratio=0.25))
            assert warm.success, warm.message
            wait_for(executor, lambda: bool(results), "the first result", 120, [curator])
            rss_before = _rss_mb(curator.proc.pid)
            began = time.monotonic()
            got = flood(node, executor, dataset="flood", n=50, seconds=10.0, malformed_every=5)
            assert time.monotonic() - began < 10.0 + 30.0
            assert curator.alive(), curator.output()[-3000:]
            assert got.answered == got.sent == 50, got
            assert got.worst_answer_s < ANSWER_BOUND_S, got
            assert got.refused_malformed == 10 and not got.unexpected, got
            assert got.refused_busy > 0 and got.accepted + got.refused_busy + 10 == 50, got
            log = curator.output()
            assert f"busy: {MAX_QUEUED} queued" in log, log[-3000:]

            # Queued ones can be cancelled by id; an unknown id is refused with the reason.
            queued = got.accepted_ids[-1]
            cancelled = call(node, executor, CancelCuration, "/curator/cancel",
                             CancelCuration.Request(curation_id=queued))
            assert cancelled.success and "queued" in cancelled.message, cancelled.message
            again = call(node, executor, CancelCuration, "/curator/cancel",
                         CancelCuration.Request(curation_id=queued))
            assert not again.success and queued in again.message
            for request_id in got.accepted_ids[:-1]:
                call(node, executor, CancelCuration, "/curator/cancel",
                     CancelCuration.Request(curation_id=request_id))
            wait_for(executor, lambda: _state(diagnostics) in ("cancelled", "done", "idle"),
                     "the queue drained", 60, [curator])

            # Healthy on /diagnostics: the periodic status is OK, the rejections counted.
            time.sleep(1.5)
            wait_for(executor, lambda: bool(_curator_status(diagnostics)), "diagnostics")
            periodic = [s for s in _curator_status(diagnostics)
                        if not s.message.startswith("rejected")]
            assert periodic[-1].level == DiagnosticStatus.OK, periodic[-1]
            values = {kv.key: kv.value for kv in periodic[-1].values}
            assert int(values["rejected"]) == 10 and int(values["refused_busy"]) > 0, values
            assert _rss_mb(curator.proc.pid) < rss_before + 64, "memory grew with the flood"

            # A running job is cancelled: its worker process ends, nothing is published.
            frozen = call(node, executor, Curate, "/curator/curate",
                          Curate.Request(dataset="flood", method="random", ratio=0.25))
            assert frozen.success, frozen.message
            # A retry of that request (same id) gets the same answer and is not queued again.
            again = call(node, executor, Curate, "/curator/curate", Curate.Request(
                dataset="flood", method="random", ratio=0.25, request_id=frozen.request_id))
            assert again == frozen
            wait_for(executor, lambda: _worker_pid(diagnostics, frozen.request_id) > 0,
                     "its worker process", 30, [curator])
            worker = _worker_pid(diagnostics, frozen.request_id)
            os.kill(worker, signal.SIGSTOP)  # held in the middle of its job
            published = len(results)
            stop = call(node, executor, CancelCuration, "/curator/cancel",
                        CancelCuration.Request(curation_id=""))
            assert stop.success and "running" in stop.message, stop.message
            wait_for(executor, lambda: f"cancelled {frozen.request_id}" in curator.output(),
                     "the running job cancelled", 30, [curator])
            assert not Path(f"/proc/{worker}").exists(), "the worker process outlived its cancel"
            executor.spin_once(timeout_sec=0.5)
            assert len(results) == published
            assert f"repeated request {frozen.request_id}: answered as before" in curator.output()
            # and nothing runs after it: the retry was not queued behind it
            settle = time.monotonic() + 2.0
            wait_for(executor, lambda: time.monotonic() > settle, "diagnostics after the cancel")
            assert _state(diagnostics) == "cancelled", diagnostics[-1]

            # Shutdown in the middle of a job: the node ends cleanly, the worker with it, and
            # nothing of the job is written (the report directory is as it was).
            report = bags / "flood_report"
            before = _hashes(report) if report.exists() else {}
            last = call(node, executor, Curate, "/curator/curate",
                        Curate.Request(dataset="flood", method="random", ratio=0.25))
            assert last.success, last.message
            wait_for(executor, lambda: _worker_pid(diagnostics, last.request_id) > 0,
                     "its worker process", 30, [curator])
            worker = _worker_pid(diagnostics, last.request_id)
            os.kill(worker, signal.SIGSTOP)
            executor.shutdown()
        curator.proc.send_signal(signal.SIGINT)
        assert curator.proc.wait(timeout=30) == 0, curator.output()[-3000:]
        assert not Path(f"/proc/{worker}").exists(), "the worker process outlived the node"
        assert "Traceback" not in curator.output(), curator.output()[-3000:]
        assert (_hashes(report) if report.exists() else {}) == before
    finally:
        curator.stop()


def _state(diagnostics: list) -> str:
    statuses = [s for s in _curator_status(diagnostics) if not s.message.startswith("rejected")]
    if not statuses:
        return ""
    values = {kv.key: kv.value for kv in statuses[-1].values}
    return "" if int(values.get("queued", 1)) or values.get("running") else values["state"]
