"""The curator under a request flood: many ``~/curate`` requests in a short time, some of them
malformed, sent without waiting for the answers; every one must be answered at once.

:func:`flood` sends from a client node to a running curator and times each answer;
:func:`run_flood` starts the curator as ``ros2 run`` would (the ament index's executable, its
own process) on a dataset, floods it, cancels what it queued and stops it: what the fault
benchmark (``athena-ros bench faults``) calls.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

#: Requests the curator must refuse, cycled through: a name escaping the bag root, an unknown
#: method, ratios outside [0, 1), a dataset that does not exist.
MALFORMED = (
    {"dataset": "../escape", "method": "random", "ratio": 0.25},
    {"dataset": "", "method": "no_such_method", "ratio": 0.25},
    {"dataset": "", "method": "random", "ratio": 1.5},
    {"dataset": "", "method": "random", "ratio": float("nan")},
    {"dataset": "no_such_dataset", "method": "random", "ratio": 0.25},
)


@dataclass
class FloodResult:
    """What a flood got back: counts, and the answer times (s) from sending to answer."""

    sent: int
    answered: int
    accepted: int
    refused_busy: int
    refused_malformed: int
    worst_answer_s: float
    median_answer_s: float
    accepted_ids: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)  # a malformed one accepted, ...

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def flood(node, executor, *, dataset: str, method: str = "random", n: int = 50,
          seconds: float = 10.0, malformed_every: int = 5, answer_within_s: float = 30.0,
          service: str = "/curator/curate") -> FloodResult:
    """Send ``n`` Curate requests evenly over ``seconds`` (every ``malformed_every``-th one
    malformed, :data:`MALFORMED`) without waiting for answers, spinning ``executor`` (which
    has ``node``); then wait at most ``answer_within_s`` for the rest."""
    import math

    from athena_msgs.srv import Curate

    from athena_ros.nodes.common import ServiceCallError, new_request_id

    client = node.create_client(Curate, service)
    try:
        deadline = time.monotonic() + 60.0
        while not client.service_is_ready():
            if time.monotonic() > deadline:
                raise ServiceCallError(f"service {service} did not appear within 60 s")
            executor.spin_once(timeout_sec=0.05)
        pending: list[tuple[bool, float, Any]] = []  # (malformed, sent at, future)
        answers: list[tuple[bool, float, Any]] = []  # (malformed, seconds, response)
        answered_at: dict[int, float] = {}  # stamped when the executor delivers the answer
        began = time.monotonic()
        for k in range(n):
            while time.monotonic() < began + k * seconds / n:
                executor.spin_once(timeout_sec=0.01)
            bad = malformed_every > 0 and k % malformed_every == malformed_every - 1
            fields = MALFORMED[(k // max(1, malformed_every)) % len(MALFORMED)] if bad else {
                "dataset": dataset, "method": method, "ratio": 0.25}
            request = Curate.Request(request_id=new_request_id(), **fields)
            future = client.call_async(request)
            future.add_done_callback(lambda _, k=k: answered_at.setdefault(k, time.monotonic()))
            pending.append((bad, time.monotonic(), future))
        wait_end = time.monotonic() + answer_within_s
        while any(not f.done() for _, _, f in pending) and time.monotonic() < wait_end:
            executor.spin_once(timeout_sec=0.01)
        for k, (bad, sent_at, future) in enumerate(pending):
            if future.done():
                seconds_taken = answered_at.get(k, time.monotonic()) - sent_at
                answers.append((bad, seconds_taken, future.result()))
    finally:
        node.destroy_client(client)
    times = sorted(t for _, t, _ in answers)
    unexpected = [f"malformed request accepted: {r.message}" for bad, _, r in answers
                  if bad and r.success]
    return FloodResult(
        sent=n, answered=len(answers),
        accepted=sum(r.success for _, _, r in answers),
        refused_busy=sum(not r.success and r.message.startswith("busy:")
                         for _, _, r in answers),
        refused_malformed=sum(bad and not r.success for bad, _, r in answers),
        worst_answer_s=round(times[-1], 3) if times else math.inf,
        median_answer_s=round(times[len(times) // 2], 3) if times else math.inf,
        accepted_ids=[r.request_id for _, _, r in answers if r.success],
        unexpected=unexpected,
    )


def run_flood(bag_root: Path | str, dataset: str, log_dir: Path | str, *, n: int = 50,
              seconds: float = 10.0, malformed_every: int = 5, max_queued: int = 4
              ) -> FloodResult:
    """Start a curator on ``bag_root``/``dataset`` (a dataset with demos; the ``random``
    method needs no checkpoint), flood it, cancel what it queued, stop it (SIGINT); the
    curator's log is ``log_dir``/curator.log. The environment picks the ROS domain."""
    import rclpy
    from ament_index_python.packages import get_package_prefix
    from athena_msgs.srv import CancelCuration
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor

    from athena_ros.nodes.common import call_service, param_args

    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    exe = Path(get_package_prefix("athena_ros")) / "lib" / "athena_ros" / "curator"
    params = {"bag_root": str(bag_root), "dataset": dataset, "method": "random", "checkpoint": "''",
              "curate_on_start": False, "max_queued": max_queued}
    Path(log_dir).mkdir(parents=True, exist_ok=True)
    with open(Path(log_dir) / "curator.log", "w") as log:
        proc = subprocess.Popen([str(exe), "--ros-args", *param_args(params)], stdout=log,
                                stderr=subprocess.STDOUT, start_new_session=True)
        context = Context()
        rclpy.init(context=context)
        try:
            node = rclpy.create_node("athena_flood", context=context)
            executor = SingleThreadedExecutor(context=context)
            executor.add_node(node)
            result = flood(node, executor, dataset=dataset, n=n, seconds=seconds,
                           malformed_every=malformed_every)
            cancel = node.create_client(CancelCuration, "/curator/cancel")
            for request_id in result.accepted_ids:
                call_service(cancel, CancelCuration.Request(curation_id=request_id),
                             spin=lambda s: executor.spin_once(timeout_sec=s))
        finally:
            rclpy.try_shutdown(context=context)
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
    return result
