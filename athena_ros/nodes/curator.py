"""curator: ATHENA curation beside the robot (``ros2 run athena_ros curator``).

``~/curate`` (athena_msgs/srv/Curate) answers at once, accepted or rejected; the job runs on a
worker thread (:func:`athena_ros.curation.job.curate`) while the node keeps serving, reports
progress on ``/diagnostics`` and publishes every demo's score on ``/athena/retained_demos``
(reliable, transient_local, depth 1), with a JSON + PNG report beside the dataset. Started with
no parameters it curates the default dataset with the default checkpoint once, then serves.
With ``launcher: torchrun`` an influence job runs as ``nproc`` torch.distributed ranks
(:mod:`athena_ros.curation.launch`); ``device`` picks cpu or cuda.
"""

from __future__ import annotations

import dataclasses
import threading
from pathlib import Path

from athena_msgs.msg import CurationResult, DemoScore, TaskCount
from athena_msgs.srv import Curate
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
from athena_ros.curation.launch import curate_args, curate_torchrun
from athena_ros.episodes.ids import InvalidNameError, validate_name
from athena_ros.episodes.mapping import load_mapping
from athena_ros.influence.config import InfluenceConfig
from athena_ros.influence.plugins import PluginError, resolve_factory
from athena_ros.nodes.common import LATCHED, Diagnostics, bound_work, run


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
        self.create_service(Curate, "~/curate", self._on_curate)
        self._worker: threading.Thread | None = None
        self._lock = threading.Lock()
        self.diagnostics.values = {"state": "idle"}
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
                self._start(self.dataset, self.method, self.ratio)
            else:
                self.get_logger().warning(
                    f"no dataset at {self.bag_root / self.dataset}; waiting for ~/curate"
                )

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
            report_dir = self.bag_root / f"{dataset}_report"
            if self.launcher == "torchrun" and method in INFLUENCE_METHODS:
                outcome = curate_torchrun(self.nproc, curate_args(
                    self.bag_root / dataset, method, ratio, self.checkpoint,
                    self.influence_config, self.min_rollouts, self.mapping_arg, self.task,
                    device=self.config.runtime.device, adapter=self.adapter,
                    cache_dir=feature_cache(self.config, report_dir, None)))
            else:
                outcome = curate(
                    self.bag_root / dataset, method, ratio, self.checkpoint, self.config,
                    self.min_rollouts, self.mapping, self.task, adapter=self.adapter,
                    report=report_dir,
                )
            report = write_report(outcome, report_dir)
        except (CurationError, ValueError, OSError, RuntimeError) as exc:
            d.level, d.message = DiagnosticStatus.ERROR, f"curation failed: {exc}"
            d.values = {"state": "failed", "dataset": dataset, "method": method}
            self.get_logger().error(d.message)
            d.publish()
            return
        for reason in outcome.skipped:
            self.get_logger().warning(f"skipped {reason}")
        for demo in (d for d in outcome.demos if d.flagged):
            self.get_logger().warning(f"flagged {demo.episode_id}: {demo.flagged}")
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
