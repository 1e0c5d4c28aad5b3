"""curator: ATHENA curation beside the robot (``ros2 run athena_ros curator``).

``~/curate`` (athena_msgs/srv/Curate) answers at once, accepted or rejected; the job runs on a
worker thread (:func:`athena_ros.curation.launch.run_curation`) while the node keeps serving,
reports progress on ``/diagnostics`` and publishes every demo's score on ``/athena/retained_demos``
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
from athena_msgs.srv import Curate
from diagnostic_msgs.msg import DiagnosticStatus
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node

from athena_ros.curation.job import CurationError, CurationOutcome, check_request
from athena_ros.curation.launch import load_config, run_curation
from athena_ros.curation.request import CurationRequest, node_parameters
from athena_ros.episodes.ids import InvalidNameError, validate_name
from athena_ros.episodes.mapping import load_mapping
from athena_ros.influence.plugins import PluginError, resolve_factory
from athena_ros.nodes.common import LATCHED, Diagnostics, bound_work, run

T = TypeVar("T")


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
        self.config = self._required("influence_config", lambda: load_config(influence_config))
        self.mapping = self._required("mapping", lambda: load_mapping(request.mapping))
        if request.adapter:
            self._required("adapter", lambda: resolve_factory(request.adapter))
        self.method, self.ratio = self.request.method, self.request.ratio
        self.diagnostics = Diagnostics(self)
        self.publisher = self.create_publisher(CurationResult, topic, LATCHED)
        self.create_service(Curate, "~/curate", self._on_curate)
        self._worker: threading.Thread | None = None
        self._lock = threading.Lock()
        self.diagnostics.values = {"state": "idle"}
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
                self._start(self.dataset, self.method, self.ratio)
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
        try:
            validate_name(dataset, "dataset")
            check_request(method, request.ratio)
            if not (self.bag_root / dataset).is_dir():
                raise CurationError(f"no dataset {dataset!r} under {self.bag_root}")
            self._start(dataset, method, float(request.ratio))
        except (CurationError, InvalidNameError, RuntimeError) as exc:
            self.diagnostics.reject(f"curate: {exc}")
            response.success, response.message = False, str(exc)
            return response
        response.success = True
        response.message = f"curating {dataset} with {method} at ratio {request.ratio}"
        return response

    def _start(self, dataset: str, method: str, ratio: float) -> None:
        with self._lock:
            if self._worker is not None and self._worker.is_alive():
                raise RuntimeError("a curation is already running; try again when it is done")
            self._worker = threading.Thread(
                target=self._work, args=(dataset, method, ratio), daemon=True
            )
            self._worker.start()

    def _work(self, dataset: str, method: str, ratio: float) -> None:
        d = self.diagnostics
        d.values = {"state": "running", "dataset": dataset, "method": method, "ratio": ratio}
        d.message = f"curating {dataset} ({method}, ratio {ratio})"
        d.publish()
        self.get_logger().info(d.message)
        try:
            request = dataclasses.replace(self.request, bags=self.bag_root / dataset,
                                          method=method, ratio=ratio)
            done = run_curation(request, self.config)
            outcome, report = done.outcome, done.report
        except (CurationError, ValueError, OSError, RuntimeError) as exc:
            d.level, d.message = DiagnosticStatus.ERROR, f"curation failed: {exc}"
            d.values = {"state": "failed", "dataset": dataset, "method": method}
            self.get_logger().error(d.message)
            d.publish()
            return
        for reason in outcome.skipped:
            self.get_logger().warning(f"skipped {reason}")
        self.publisher.publish(result_msg(outcome, self.get_clock().now().to_msg()))
        d.level, d.message = DiagnosticStatus.OK, (
            f"kept {len(outcome.kept_ids)} of {len(outcome.demos)} demos of {dataset}"
        )
        d.values = {"state": "done", "dataset": dataset, "method": method, "ratio": ratio,
                    "report": str(report["json"]), "seconds": f"{outcome.seconds:.1f}"}
        d.publish()
        self.get_logger().info(f"{d.message}; report {report['json']}")


def main() -> None:
    run(Curator)


if __name__ == "__main__":
    main()
