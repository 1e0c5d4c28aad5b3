"""curator: ATHENA curation beside the robot (``ros2 run athena_ros curator``).

``~/curate`` (athena_msgs/srv/Curate) answers at once: queued (with its request id), or refused
with the reason (malformed; ``busy: N queued`` beyond ``max_queued`` waiting requests; a
repeated request id gets its first answer). One job runs at a time, in a worker process
(:mod:`athena_ros.curation.jobs`, :func:`athena_ros.curation.launch.run_curation`), while the
node keeps serving; ``~/cancel`` (athena_msgs/srv/CancelCuration) drops a queued request or
ends the running one, and a shutdown ends it too: a cancelled job publishes nothing, and its
report files are each old or new, never torn (:mod:`athena_ros.curation.report_files`).
Progress goes to ``/diagnostics``; every demo's score is published on ``/athena/retained_demos``
(reliable, transient_local, depth 1), with a JSON + PNG report beside the dataset. Started with
no parameters it curates the default dataset with the default checkpoint once, then serves.
Its parameters are the fields of :class:`athena_ros.curation.request.CurationRequest` (the
flags of ``athena-ros curate``) plus ``bag_root``/``dataset``, ``influence_config`` and the
node's own; with ``launcher: torchrun`` a job runs as ``nproc`` torch.distributed ranks
(:mod:`athena_ros.curation.launch`); ``device`` picks cpu or cuda.
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

from athena_msgs.msg import CurationResult, DemoScore, TaskCount
from athena_msgs.srv import CancelCuration, Curate
from diagnostic_msgs.msg import DiagnosticStatus
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node

from athena_ros.curation import methods
from athena_ros.curation.job import CurationError, CurationOutcome
from athena_ros.curation.jobs import Busy, Cancelled, Job, JobQueue, run_in_child
from athena_ros.curation.launch import load_config, run_curation
from athena_ros.curation.request import CurationRequest, node_parameters
from athena_ros.episodes.ids import InvalidNameError, validate_name
from athena_ros.episodes.mapping import load_mapping
from athena_ros.influence.plugins import PluginError, resolve_factory
from athena_ros.nodes.common import (
    LATCHED,
    Diagnostics,
    ReplyCache,
    bound_work,
    new_request_id,
    run,
)

T = TypeVar("T")


def result_msg(outcome: CurationOutcome, stamp, result_file: str = "") -> CurationResult:
    """The ``CurationResult`` message of a curation outcome (``result_file``: its JSON)."""
    msg = CurationResult(
        dataset=outcome.dataset, method=outcome.method, ratio=outcome.ratio,
        granularity=outcome.granularity, result_file=str(result_file),
        checkpoint_id=outcome.checkpoint_id, rollouts_used=outcome.rollouts_used,
        demos=[DemoScore(episode_id=d.episode_id, task=d.task, score=d.score, kept=d.kept)
               for d in outcome.demos],
        tasks=[TaskCount(task=t, total=c["total"], kept=c["kept"])
               for t, c in sorted(outcome.tasks.items())],
        skipped=list(outcome.skipped),
        source_format=outcome.source_reading.get("format", ""),
        mapping=outcome.source_reading.get("mapping", ""),
        mapping_hash=outcome.source_reading.get("mapping_hash", ""),
        adapter=outcome.adapter.get("spec", ""),
    )
    msg.header.stamp = stamp
    msg.header.frame_id = "curator"
    return msg


class Curator(Node):
    def __init__(self) -> None:
        super().__init__("curator")
        self.bag_root = Path(self.declare_parameter("bag_root", "bags").value)
        self.dataset = self.declare_parameter("dataset", "sim_demo").value
        # The request's fields (curation.request): the same names, helps and defaults as
        # `athena-ros curate`'s flags; "" stands for none.
        values = {name: self.declare_parameter(
                      name, default, ParameterDescriptor(description=help_text)).value
                  for name, (default, help_text) in node_parameters().items()}
        influence_config = self.declare_parameter("influence_config", "").value
        self.curate_on_start = bool(self.declare_parameter("curate_on_start", True).value)
        topic = self.declare_parameter("result_topic", "/athena/retained_demos").value
        # A request, config, mapping or plug-in that cannot work stops the node here, not at
        # the first curation.
        self.request = request = self._required("request", lambda: CurationRequest.from_parameters(
            values, self.bag_root / self.dataset))
        self._required("launcher/nproc", request.check)
        # "" is the shipped config/influence.yaml (the CLI reads ./config/influence.yaml when
        # present); a file overlays the shipped one
        self.config = self._required("influence_config",
                                     lambda: load_config(influence_config, fallback=None))
        self.mapping = self._required("mapping", lambda: load_mapping(request.mapping))
        if request.adapter:
            self._required("adapter", lambda: resolve_factory(request.adapter))
        self.method, self.ratio = request.method, request.resolved().ratio
        self.granularity = request.granularity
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
            f"{self.request.checkpoint}, method {self.method}, ratio {self.ratio}, mapping "
            f"{self.mapping.name}" + (f", task {self.request.task}" if self.request.task else "")
            + (f", adapter {self.request.adapter}" if self.request.adapter else "")
        )
        if self.curate_on_start:
            if (self.bag_root / self.dataset).is_dir():
                self._start(new_request_id(), self.dataset, self.method, self.ratio,
                            self.granularity)
            else:
                self.get_logger().warning(
                    f"no dataset at {self.bag_root / self.dataset}; waiting for ~/curate"
                )

    def _required(self, parameter: str, make: Callable[[], T]) -> T:
        """``make()``, or the node stops with the reason when ``parameter`` is unusable."""
        try:
            return make()
        except (CurationError, PluginError, ValueError) as exc:
            self.get_logger().fatal(f"parameter {parameter}: {exc}")
            raise SystemExit(2) from None

    def _on_curate(self, request: Curate.Request, response: Curate.Response):
        dataset = request.dataset or self.dataset
        method = request.method or self.method
        response.request_id = request.request_id or new_request_id()
        # ratio < 0 (the field's default): the node's ratio for its own method, else the
        # method's pre-registered one
        ratio = None if request.ratio < 0 else float(request.ratio)
        if ratio is None and not request.method:
            ratio = self.ratio
        granularity = request.granularity or self.granularity  # "": the node's
        try:
            validate_name(dataset, "dataset")
            ratio = methods.resolve_ratio(method, ratio)
            methods.check_granularity(method, granularity)
            if not (self.bag_root / dataset).is_dir():
                raise CurationError(f"no dataset {dataset!r} under {self.bag_root}")
        except (CurationError, InvalidNameError) as exc:
            self.diagnostics.reject(f"curate: {exc}")
            response.success, response.message = False, str(exc)
            return response
        try:
            place = self._start(response.request_id, dataset, method, ratio, granularity)
        except Busy as exc:
            self.refused_busy += 1
            self.get_logger().warning(f"curate {response.request_id}: refused, {exc}")
            response.success, response.message = False, str(exc)
            return response
        response.success = True
        response.message = (f"queued {response.request_id} ({place} ahead): curating {dataset} "
                            f"with {method} at ratio {ratio}" + (
                                f", granularity {granularity}" if granularity != "demo" else ""))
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

    def _start(self, request_id: str, dataset: str, method: str, ratio: float,
               granularity: str) -> int:
        """Queue a curation; the number of requests ahead of it. :class:`Busy` if full."""
        job = Job(request_id, f"{dataset} ({method}, ratio {ratio}, {granularity})",
                  {"dataset": dataset, "method": method, "ratio": ratio,
                   "granularity": granularity})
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

    def _work(self, job: Job) -> None:
        dataset, method, ratio = (job.payload[k] for k in ("dataset", "method", "ratio"))
        d = self.diagnostics
        d.level, d.message = DiagnosticStatus.OK, f"curating {job.what}"
        d.values = {"state": "running", "dataset": dataset, "method": method, "ratio": ratio}
        self._status()
        self._publish(d.publish)
        self.get_logger().info(f"{d.message} [{job.request_id}]")
        try:
            request = dataclasses.replace(self.request, bags=self.bag_root / dataset,
                                          method=method, ratio=ratio,
                                          granularity=job.payload["granularity"])
            done = run_in_child(job, run_curation, request, self.config, threads=self.threads)
            outcome, report = done.outcome, done.report
        except Cancelled:
            d.level, d.message = DiagnosticStatus.OK, f"cancelled {job.request_id}"
            d.values = {"state": "cancelled", "dataset": dataset, "method": method}
            self.get_logger().info(f"{d.message}: {job.what}; nothing published")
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
        for demo in (d for d in outcome.demos if d.flagged):
            self.get_logger().warning(f"flagged {demo.episode_id}: {demo.flagged}")
        self._publish(lambda: self.publisher.publish(
            result_msg(outcome, self.get_clock().now().to_msg(), report["json"])))
        d.level, d.message = DiagnosticStatus.OK, (
            f"kept {len(outcome.kept_ids)} of {len(outcome.demos)} demos of {dataset}"
        )
        if warning := (outcome.coverage or {}).get("warning"):  # below projection.min_coverage
            d.level, d.message = DiagnosticStatus.WARN, f"{d.message}; {warning}"
            self.get_logger().warning(warning)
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
