"""labeler: rollout labels into the bags' ``custom_data``, each with a verdict.

Labels come from the ``~/label`` service (:class:`LabelRollout`, what ``athena-ros label``
calls: the answer says written, pending or rejected, with the reason) and from
``/athena/rollout_labels`` (:class:`RolloutLabel`: operators' ``ros2 topic pub`` and the
automatic labels of policy_runner; the verdict is logged, a rejection also on /diagnostics).
Each label is validated (safe id, a known source, the episode's directory resolves inside the
dataset directory, it is a rollout) and written atomically by the core (operator labels
override automatic ones; the history is kept in the bag). Each written label is announced on
``/athena/episodes``.

A label for an episode with a ``.recording`` marker is pending: journaled in
``<dataset>/.pending_labels.json`` (replayed at start-up, so it survives a restart) and written
once the bag is complete: at its ``saved`` event, or, when its recorder is gone (a stale
marker: no recorder reports recording it), after a restarted recorder recovers the episode
(repairs its MCAP). A pending label is rejected, with the reason, if the episode is discarded
or cannot be recovered.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from athena_msgs.msg import EpisodeEvent, RolloutLabel
from athena_msgs.srv import LabelRollout
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.node import Node

from athena_ros.episodes import facts as F
from athena_ros.episodes.errors import EpisodeError
from athena_ros.episodes.ids import InvalidNameError, episode_dir, validate_name
from athena_ros.episodes.labels import read_metadata, set_label
from athena_ros.episodes.pending import PendingLabel, PendingLabels, episode_state, recording_kind
from athena_ros.episodes.recording import MARKER
from athena_ros.nodes.common import (
    Diagnostics,
    ReplyCache,
    ServiceCallError,
    call_service,
    events_qos,
    run,
    to_ns,
    to_time,
)

WRITTEN, PENDING, REJECTED = (
    LabelRollout.Response.STATUS_WRITTEN,
    LabelRollout.Response.STATUS_PENDING,
    LabelRollout.Response.STATUS_REJECTED,
)
_SOURCES = (RolloutLabel.SOURCE_OPERATOR, RolloutLabel.SOURCE_AUTO)


@dataclass
class Verdict:
    status: str
    reason: str
    path: str = ""


class Labeler(Node):
    def __init__(self) -> None:
        super().__init__("labeler")
        self.bag_root = Path(self.declare_parameter("bag_root", "bags").value)
        self.dataset = validate_name(self.declare_parameter("dataset", "sim_demo").value, "dataset")
        labels_topic = self.declare_parameter("labels_topic", "/athena/rollout_labels").value
        events_topic = self.declare_parameter("events_topic", "/athena/episodes").value
        self.stale_after_s = float(self.declare_parameter("stale_after_s", 3.0).value)
        self.dataset_dir = self.bag_root / self.dataset
        self.diagnostics = Diagnostics(self)
        self.events = self.create_publisher(EpisodeEvent, events_topic, events_qos())
        self.pending = PendingLabels(self.dataset_dir)
        for problem in self.pending.load():
            self.get_logger().warning(problem)
        self.recording_seen: dict[str, float] = {}  # episode id -> when a recorder reported it
        self.applied = 0
        # A retried label (its reply lost) is written once, not twice into the label history.
        self.create_service(LabelRollout, "~/label", ReplyCache(
            lambda r: r.request_id, logger=self.get_logger()).wrap(self._on_request))
        self.create_subscription(RolloutLabel, labels_topic, self._on_label, 50)
        self.create_subscription(EpisodeEvent, events_topic, self._on_event, events_qos())
        self.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, 50)
        self.create_timer(1.0, self._check)
        self.get_logger().info(f"labeling rollouts of {self.dataset_dir}")
        if self.pending.labels:
            self.get_logger().info(
                f"replayed {len(self.pending.labels)} pending label(s) from {self.pending.path}"
            )
        self._check()

    # ---- inputs ----------------------------------------------------------------------
    def _on_request(self, request: LabelRollout.Request, response: LabelRollout.Response):
        verdict = self._label(
            request.episode_id, request.success, request.source or RolloutLabel.SOURCE_OPERATOR,
            request.note, None, request.dataset,
        )
        response.accepted = verdict.status != REJECTED
        response.status, response.reason, response.path = (
            verdict.status, verdict.reason, verdict.path)
        return response

    def _on_label(self, msg: RolloutLabel) -> None:
        self._label(msg.episode_id, msg.success, msg.source, msg.note, to_ns(msg.stamp) or None)

    def _on_event(self, event: EpisodeEvent) -> None:
        if event.dataset != self.dataset:
            return
        if event.event == EpisodeEvent.EVENT_STARTED:
            self.recording_seen[event.episode_id] = time.monotonic()
        elif event.event in (EpisodeEvent.EVENT_SAVED, EpisodeEvent.EVENT_DISCARDED):
            self.recording_seen.pop(event.episode_id, None)
            self._retry(event.episode_id)

    def _on_diagnostics(self, array: DiagnosticArray) -> None:
        """Recorders report the episode they are recording: a marker nobody reports is stale."""
        now = time.monotonic()
        for status in array.status:
            for kv in status.values:
                if kv.key == "recording" and kv.value not in ("", "none"):
                    self.recording_seen[kv.value] = now

    # ---- verdicts --------------------------------------------------------------------
    def _label(self, episode_id: str, success: bool, source: str, note: str,
               stamp_ns: int | None, dataset: str = "") -> Verdict:
        """Validate one label and write it, queue it, or reject it; log the verdict."""
        try:
            verdict = self._decide(episode_id, success, source, note, stamp_ns, dataset)
        except (ValueError, InvalidNameError, EpisodeError) as exc:
            verdict = Verdict(REJECTED, str(exc))
        what = f"{'success' if success else 'failure'} label for {episode_id!r} from {source!r}"
        if verdict.status == REJECTED:
            self.diagnostics.reject(f"{what}: {verdict.reason}")
        else:
            self.get_logger().info(f"{what}: {verdict.status}: {verdict.reason}")
        return verdict

    def _decide(self, episode_id: str, success: bool, source: str, note: str,
                stamp_ns: int | None, dataset: str) -> Verdict:
        validate_name(episode_id)
        if source not in _SOURCES:
            raise ValueError(f"unknown label source {source!r}: expected one of {list(_SOURCES)}")
        if dataset and dataset != self.dataset:
            raise ValueError(f"this labeler labels dataset {self.dataset!r}, not {dataset!r}")
        path = episode_dir(self.bag_root, self.dataset, episode_id)
        if not path.is_dir():
            raise ValueError(f"unknown episode {episode_id!r} in dataset {self.dataset} "
                             f"({self.dataset_dir})")
        if not (path / MARKER).exists():
            return self._write(path, episode_id, success, source, note, stamp_ns)
        kind = recording_kind(path)
        if kind != F.KIND_ROLLOUT:
            raise ValueError(f"only rollouts are labeled, {episode_id} is kind {kind!r}")
        self.pending.add(PendingLabel(episode_id, bool(success), source, note,
                                      stamp_ns or time.time_ns()))
        seen = self.recording_seen.get(episode_id)
        if seen is not None and time.monotonic() - seen < self.stale_after_s:
            why = "the episode is still recording; the label is written when it is saved"
        else:
            why = (f"no recorder is recording this episode (stale {MARKER} marker: its recorder "
                   f"is gone); the label is kept in {self.pending.path} and written once a "
                   f"recorder on dataset {self.dataset} recovers the episode (restart it)")
        self._update_diagnostics()
        return Verdict(PENDING, why, str(path))

    def _write(self, path: Path, episode_id: str, success: bool, source: str, note: str,
               stamp_ns: int | None) -> Verdict:
        applied = set_label(path, success, source, note, stamp_ns, within=self.dataset_dir)
        custom = read_metadata(path).get("custom_data") or {}
        self.applied += 1
        self._update_diagnostics()
        self.events.publish(
            EpisodeEvent(
                episode_id=episode_id, dataset=self.dataset,
                task=str(custom.get(F.KEY_TASK, "")), kind=str(custom.get(F.KEY_KIND, "")),
                event=EpisodeEvent.EVENT_LABELED, path=str(path),
                length=_int(custom.get(F.KEY_LENGTH)),
                stamp=to_time(self.get_clock().now().nanoseconds),
            )
        )
        reason = ("written" if applied
                  else "kept in the label history (an operator label stands)")
        return Verdict(WRITTEN, f"{reason} in {path / 'metadata.yaml'}", str(path))

    # ---- pending labels --------------------------------------------------------------
    def _retry(self, episode_id: str) -> None:
        """Write (or reject) the pending labels of ``episode_id`` once its bag is complete."""
        try:
            path = episode_dir(self.bag_root, self.dataset, episode_id)
            state, reason = episode_state(path)
        except InvalidNameError as exc:
            state, reason = "gone", str(exc)
        if state == "wait":
            return
        rejections = []
        for label in self.pending.of(episode_id):
            what = (f"pending {'success' if label.success else 'failure'} label for "
                    f"{episode_id!r} from {label.source!r}")
            if state == "gone":
                rejections.append(f"{what}: {reason}")
                continue
            try:
                verdict = self._write(path, episode_id, label.success, label.source,
                                      label.note, label.stamp_ns)
                self.get_logger().info(f"{what}: {verdict.reason}")
            except (ValueError, EpisodeError) as exc:
                rejections.append(f"{what}: {exc}")
        # Forget the labels before announcing their rejection: whoever sees the rejection on
        # /diagnostics finds the pending file already updated.
        self.pending.remove(episode_id)
        for message in rejections:
            self.diagnostics.reject(message)
        self._update_diagnostics()

    def _check(self) -> None:
        """Every second: pending labels whose bag became complete, and the bag root."""
        for episode_id in self.pending.episode_ids():
            self._retry(episode_id)
        self._update_diagnostics()

    def _update_diagnostics(self) -> None:
        d = self.diagnostics
        d.values = {"labels_applied": self.applied, "labels_pending": len(self.pending.labels)}
        if not self.bag_root.is_dir():
            message = f"bag_root {self.bag_root} does not exist: no episode can be labeled"
            if d.message != message:
                self.get_logger().warning(message)
            d.level, d.message = DiagnosticStatus.WARN, message
        elif self.pending.labels:
            now = time.monotonic()
            stale = [e for e in self.pending.episode_ids()
                     if now - self.recording_seen.get(e, -1e9) >= self.stale_after_s]
            d.level = DiagnosticStatus.WARN if stale else DiagnosticStatus.OK
            d.message = f"{len(self.pending.labels)} label(s) pending" + (
                f"; recorder gone, waiting for the recovery of {', '.join(stale)}" if stale
                else "")
        else:
            d.level, d.message = DiagnosticStatus.OK, "ok"


def _int(value) -> int:
    try:
        return min(max(0, int(value)), 2**32 - 1)
    except (TypeError, ValueError):
        return 0


def call_labeler(request, service: str, timeout: float):
    """The labeler's response to ``request`` (``athena-ros label``), or None if none answered:
    the service may take ``timeout`` s to appear, then two attempts of ``timeout / 2`` s each
    (the request id makes the retry of a lost reply harmless: the labeler writes the label
    once)."""
    import os

    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor

    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    context = Context()
    rclpy.init(context=context)
    try:
        node = rclpy.create_node("athena_label_cli", context=context)
        client = node.create_client(LabelRollout, service)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        try:
            return call_service(client, request, timeout_s=timeout / 2, attempts=2,
                                wait_s=timeout,
                                spin=lambda s: executor.spin_once(timeout_sec=s))
        except ServiceCallError:
            return None
    finally:
        rclpy.try_shutdown(context=context)


def main() -> None:
    run(Labeler)


if __name__ == "__main__":
    main()
