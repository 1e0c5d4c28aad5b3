"""curator: ATHENA curation beside the robot (``ros2 run athena_ros curator``).

``~/curate`` (athena_msgs/srv/Curate) answers at once: queued (with its request id), or refused
with the reason (malformed; ``busy: N queued`` beyond ``max_queued`` waiting requests; a
repeated request id gets its first answer). One job runs at a time, in a worker process
(:mod:`athena_ros.curation.jobs`, :func:`athena_ros.curation.job.curate`), while the node keeps
serving; ``~/cancel`` (athena_msgs/srv/CancelCuration) drops a queued request or ends the
running one, and a shutdown ends it too: a cancelled job publishes nothing and writes no report.
Progress goes to ``/diagnostics``; every demo's score is published on ``/athena/retained_demos``
(reliable, transient_local, depth 1), with a JSON + PNG report beside the dataset. Started with
no parameters it curates the default dataset with the default checkpoint once, then serves.
With ``launcher: torchrun`` an influence job runs as ``nproc`` torch.distributed ranks
(:mod:`athena_ros.curation.launch`); ``device`` picks cpu or cuda.
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Callable
from pathlib import Path

from athena_msgs.msg import CurationResult, DemoScore, TaskCount
from athena_msgs.srv import CancelCuration, Curate
from diagnostic_msgs.msg import DiagnosticStatus
from rclpy.node import Node

from athena_ros.curation.job import (
    INFLUENCE_METHODS,
    CurationError,
    CurationOutcome,
    check_request,
    curate,
    feature_cache,
    write_report,
)
from athena_ros.curation.jobs import Busy, Cancelled, Job, JobQueue, run_in_child
from athena_ros.curation.launch import curate_args, curate_torchrun
from athena_ros.episodes.ids import InvalidNameError, validate_name
from athena_ros.episodes.mapping import load_mapping
from athena_ros.influence.config import InfluenceConfig
from athena_ros.influence.plugins import PluginError, resolve_factory
from athena_ros.nodes.common import (
    LATCHED,
    Diagnostics,
    ReplyCache,
    bound_work,
    new_request_id,
    run,
)


def result_msg(outcome: CurationOutcome, stamp) -> CurationResult:
    """The ``CurationResult`` message of a curation outcome."""
    msg = CurationResult(
        dataset=outcome.dataset, method=outcome.method, ratio=outcome.ratio,
        checkpoint_id=outcome.checkpoint_id, rollouts_used=outcome.rollouts_used,
        demos=[DemoScore(episode_id=d.episode_id, task=d.task, score=d.score, kept=d.kept)
               for d in outcome.demos],
        tasks=[TaskCount(task=t, total=c["total"], kept=c["kept"])
               for t, c in sorted(outcome.tasks.items())],
        skipped=list(outcome.skipped),
    )
    msg.header.stamp = stamp
    msg.header.frame_id = "curator"
    return msg


class Curator(Node):
    def __init__(self) -> None:
        super().__init__("curator")
        self.bag_root = Path(self.declare_parameter("bag_root", "bags").value)
        self.dataset = self.declare_parameter("dataset", "sim_demo").value
        self.checkpoint = self.declare_parameter("checkpoint", "bags/sim_demo_policy").value
        self.method = self.declare_parameter("method", "athena").value
        self.ratio = float(self.declare_parameter("ratio", 0.25).value)
        self.min_rollouts = int(self.declare_parameter("min_rollouts", 2).value)
        # bags of other recording tools: a topic mapping, by name or YAML file ("" our own
        # topics), and the
        # task of bags that name none ("" none)
        mapping = self.declare_parameter("mapping", "").value
        self.task = self.declare_parameter("task", "").value or None
        influence_config = self.declare_parameter("influence_config", "").value
        self.adapter = self.declare_parameter("adapter", "").value or None
        if self.adapter:  # a plug-in that cannot be found stops the node here, not at curation
            try:
                resolve_factory(self.adapter)
            except PluginError as exc:
                self.get_logger().fatal(f"parameter adapter: {exc}")
                raise SystemExit(2) from None
        self.curate_on_start = bool(self.declare_parameter("curate_on_start", True).value)
        topic = self.declare_parameter("result_topic", "/athena/retained_demos").value
        self.launcher = self.declare_parameter("launcher", "none").value
        self.nproc = int(self.declare_parameter("nproc", 2).value)
        device = self.declare_parameter("device", "").value
        self.influence_config = influence_config
        self.config = (
            InfluenceConfig.from_yaml(influence_config) if influence_config else InfluenceConfig()
        )
        if device:
            self.config = dataclasses.replace(
                self.config, runtime=dataclasses.replace(self.config.runtime, device=device))
        if self.launcher not in ("none", "torchrun") or self.nproc < 1:
            self.get_logger().fatal(f"parameters launcher/nproc: launcher must be 'none' or "
                                    f"'torchrun' and nproc >= 1, got {self.launcher!r}, "
                                    f"{self.nproc}")
            raise SystemExit(2)
        self.mapping_arg = mapping
        try:
            self.mapping = load_mapping(mapping)
        except ValueError as exc:  # a mapping that cannot be found stops the node here
            self.get_logger().fatal(f"parameter mapping: {exc}")
            raise SystemExit(2) from None
        self.diagnostics = Diagnostics(self)
        self.publisher = self.create_publisher(CurationResult, topic, LATCHED)
        self.queue = JobQueue(int(self.declare_parameter("max_queued", 4).value))
        self.refused_busy = 0
        # A retried request (its reply lost) gets its first answer: queued once.
        self.create_service(Curate, "~/curate", ReplyCache(
            lambda r: r.request_id, logger=self.get_logger()).wrap(self._on_curate))
        self.create_service(CancelCuration, "~/cancel", self._on_cancel)
        self._status("idle")
        self.create_timer(0.5, self._status)  # the queue and the worker process, as they are
        self._worker = threading.Thread(target=self._serve, name="curator-jobs", daemon=True)
        self._worker.start()
        # After the service exists (importing torch takes a while): threads, nice.
        self.threads, self.nice = bound_work(self)
        self.get_logger().info(
            f"curator ready: dataset {self.bag_root / self.dataset}, checkpoint "
            f"{self.checkpoint}, method {self.method}, ratio {self.ratio}, mapping "
            f"{self.mapping.name}" + (f", task {self.task}" if self.task else "")
            + (f", adapter {self.adapter}" if self.adapter else "")
        )
        if self.curate_on_start:
            if (self.bag_root / self.dataset).is_dir():
                self._start(new_request_id(), self.dataset, self.method, self.ratio)
            else:
                self.get_logger().warning(
                    f"no dataset at {self.bag_root / self.dataset}; waiting for ~/curate"
                )

    def _on_curate(self, request: Curate.Request, response: Curate.Response):
        dataset = request.dataset or self.dataset
        method = request.method or self.method
        response.request_id = request.request_id or new_request_id()
        try:
            validate_name(dataset, "dataset")
            check_request(method, request.ratio)
            if not (self.bag_root / dataset).is_dir():
                raise CurationError(f"no dataset {dataset!r} under {self.bag_root}")
        except (CurationError, InvalidNameError) as exc:
            self.diagnostics.reject(f"curate: {exc}")
            response.success, response.message = False, str(exc)
            return response
        try:
            place = self._start(response.request_id, dataset, method, float(request.ratio))
        except Busy as exc:
            self.refused_busy += 1
            self.get_logger().warning(f"curate {response.request_id}: refused, {exc}")
            response.success, response.message = False, str(exc)
            return response
        response.success = True
        response.message = (f"queued {response.request_id} ({place} ahead): curating {dataset} "
                            f"with {method} at ratio {request.ratio}")
        return response

    def _on_cancel(self, request: CancelCuration.Request, response: CancelCuration.Response):
        state = self.queue.cancel(request.curation_id)
        if state is None:
            response.success = False
            response.message = (f"no request {request.curation_id!r} is queued or running"
                                if request.curation_id else "no curation is running")
        else:
            response.success = True
            response.message = f"cancelled {request.curation_id or 'the running request'} " \
                               f"({state})"
            self.get_logger().info(response.message)
        self._status()
        return response

    def _start(self, request_id: str, dataset: str, method: str, ratio: float) -> int:
        """Queue a curation; the number of requests ahead of it. :class:`Busy` if full."""
        job = Job(request_id, f"{dataset} ({method}, ratio {ratio})",
                  {"dataset": dataset, "method": method, "ratio": ratio})
        place = self.queue.submit(job) + (self.queue.running is not None)
        self._status()
        return place

    def _status(self, state: str | None = None) -> None:
        """Diagnostics values: the state, the queue and the worker process."""
        running = self.queue.running
        d = self.diagnostics
        d.values = {**d.values, "state": state or d.values.get("state", "idle"),
                    "queued": len(self.queue), "max_queued": self.queue.max_queued,
                    "refused_busy": self.refused_busy,
                    "running": running.request_id if running else "",
                    "worker_pid": running.pid if running else 0}

    def _serve(self) -> None:
        """The worker thread: one queued job after the other until the node closes."""
        while not self.queue.closed:
            job = self.queue.take(timeout=0.5)
            if job is not None:
                self._work(job)
                self._status()

    def _run(self, job: Job, dataset: str, method: str, ratio: float):
        """The outcome of one curation, computed in a worker process."""
        report_dir = self.bag_root / f"{dataset}_report"
        if self.launcher == "torchrun" and method in INFLUENCE_METHODS:
            return run_in_child(job, curate_torchrun, self.nproc, curate_args(
                self.bag_root / dataset, method, ratio, self.checkpoint,
                self.influence_config, self.min_rollouts, self.mapping_arg, self.task,
                device=self.config.runtime.device, adapter=self.adapter,
                cache_dir=feature_cache(self.config, report_dir, None)), threads=self.threads)
        return run_in_child(
            job, curate, self.bag_root / dataset, method, ratio, self.checkpoint, self.config,
            self.min_rollouts, self.mapping, self.task, adapter=self.adapter,
            report=report_dir, threads=self.threads,
        )

    def _work(self, job: Job) -> None:
        dataset, method, ratio = (job.payload[k] for k in ("dataset", "method", "ratio"))
        d = self.diagnostics
        d.level, d.message = DiagnosticStatus.OK, f"curating {job.what}"
        d.values = {"state": "running", "dataset": dataset, "method": method, "ratio": ratio}
        self._status()
        self._publish(d.publish)
        self.get_logger().info(f"{d.message} [{job.request_id}]")
        try:
            outcome = self._run(job, dataset, method, ratio)
            report = write_report(outcome, self.bag_root / f"{dataset}_report")
        except Cancelled:
            d.level, d.message = DiagnosticStatus.OK, f"cancelled {job.request_id}"
            d.values = {"state": "cancelled", "dataset": dataset, "method": method}
            self.get_logger().info(f"{d.message}: {job.what}; nothing published or written")
            self._publish(d.publish)
            return
        except (CurationError, ValueError, OSError, RuntimeError) as exc:
            d.level, d.message = DiagnosticStatus.ERROR, f"curation failed: {exc}"
            d.values = {"state": "failed", "dataset": dataset, "method": method}
            self.get_logger().error(d.message)
            self._publish(d.publish)
            return
        for reason in outcome.skipped:
            self.get_logger().warning(f"skipped {reason}")
        self._publish(lambda: self.publisher.publish(
            result_msg(outcome, self.get_clock().now().to_msg())))
        d.level, d.message = DiagnosticStatus.OK, (
            f"kept {len(outcome.kept_ids)} of {len(outcome.demos)} demos of {dataset}"
        )
        d.values = {"state": "done", "dataset": dataset, "method": method, "ratio": ratio,
                    "report": str(report["json"]), "seconds": f"{outcome.seconds:.1f}",
                    "request_id": job.request_id}
        self._status()
        self._publish(d.publish)
        self.get_logger().info(f"{d.message}; report {report['json']}")

    def _publish(self, publish: Callable[[], None]) -> None:
        """Publish from the worker thread unless the node is shutting down: a signal ends the
        ROS context before :meth:`close` has stopped the worker."""
        if not self.context.ok():
            return
        try:
            publish()
        except Exception as exc:  # noqa: BLE001 - the context ended between check and publish
            if self.context.ok():
                raise
            self.get_logger().info(f"not published, shutting down: {exc}")

    def close(self) -> None:
        """On shutdown: queued requests are dropped and the running one ends (its worker
        process too) before the node goes; nothing half-written is left by it."""
        dropped = self.queue.close()
        if dropped:
            self.get_logger().info(f"shutting down: {len(dropped)} queued request(s) dropped")
        self._worker.join(timeout=20.0)


def main() -> None:
    run(Curator)


if __name__ == "__main__":
    main()
