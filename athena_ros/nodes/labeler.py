"""labeler: rollout labels from the operator topic into the bags' ``custom_data``.

Takes :class:`RolloutLabel` from ``/athena/rollout_labels``: operator labels (source
``operator``) and automatic ones (source ``auto``, e.g. the simulator's success check sent by
policy_runner). Each label is validated (safe id, the episode exists in the dataset and is a
rollout, a known source) and written atomically by the core (operator labels override automatic
ones; the history is kept in the bag, so labels survive any restart). A label for an episode
that is still recording waits for its ``saved`` event. Each applied label is announced on
``/athena/episodes``.
"""

from __future__ import annotations

from athena_msgs.msg import EpisodeEvent, RolloutLabel
from rclpy.node import Node

from athena_ros.episodes import facts as F
from athena_ros.episodes.errors import EpisodeError
from athena_ros.episodes.ids import InvalidNameError, episode_dir, validate_name
from athena_ros.episodes.labels import read_metadata, set_label
from athena_ros.episodes.recording import MARKER
from athena_ros.nodes.common import Diagnostics, events_qos, run, to_ns, to_time


class Labeler(Node):
    def __init__(self) -> None:
        super().__init__("labeler")
        self.bag_root = self.declare_parameter("bag_root", "bags").value
        self.dataset = validate_name(self.declare_parameter("dataset", "sim_demo").value, "dataset")
        labels_topic = self.declare_parameter("labels_topic", "/athena/rollout_labels").value
        events_topic = self.declare_parameter("events_topic", "/athena/episodes").value
        self.diagnostics = Diagnostics(self)
        self.events = self.create_publisher(EpisodeEvent, events_topic, events_qos())
        self.pending: dict[str, list[RolloutLabel]] = {}
        self.applied = 0
        self.create_subscription(RolloutLabel, labels_topic, self._on_label, 50)
        self.create_subscription(EpisodeEvent, events_topic, self._on_event, events_qos())
        self.get_logger().info(f"labeling rollouts of {self.bag_root}/{self.dataset}")

    def _on_label(self, msg: RolloutLabel) -> None:
        try:
            validate_name(msg.episode_id)
            if msg.source not in (RolloutLabel.SOURCE_OPERATOR, RolloutLabel.SOURCE_AUTO):
                raise ValueError(f"unknown label source {msg.source!r}")
            path = episode_dir(self.bag_root, self.dataset, msg.episode_id)
            if not path.is_dir():
                raise ValueError(f"unknown episode {msg.episode_id!r} in dataset {self.dataset}")
            if (path / MARKER).exists():
                self.pending.setdefault(msg.episode_id, []).append(msg)
                self.get_logger().info(f"label for {msg.episode_id} waits for the end of it")
                return
            self._apply(path, msg)
        except (ValueError, InvalidNameError, EpisodeError) as exc:
            self.diagnostics.reject(f"label for {msg.episode_id!r}: {exc}")

    def _on_event(self, event: EpisodeEvent) -> None:
        if event.event != EpisodeEvent.EVENT_SAVED or event.dataset != self.dataset:
            return
        for msg in self.pending.pop(event.episode_id, []):
            self._on_label(msg)

    def _apply(self, path, msg: RolloutLabel) -> None:
        applied = set_label(path, msg.success, msg.source, msg.note, to_ns(msg.stamp) or None)
        custom = read_metadata(path).get("custom_data") or {}
        self.applied += 1
        self.diagnostics.values = {"labels_applied": self.applied}
        verdict = "success" if msg.success else "failure"
        self.get_logger().info(
            f"{msg.episode_id}: {verdict} from {msg.source} "
            + ("applied" if applied else "kept in history (operator label stands)")
        )
        self.events.publish(
            EpisodeEvent(
                episode_id=msg.episode_id, dataset=self.dataset,
                task=custom.get(F.KEY_TASK, ""), kind=custom.get(F.KEY_KIND, ""),
                event=EpisodeEvent.EVENT_LABELED, path=str(path),
                length=int(custom.get(F.KEY_LENGTH, 0)),
                stamp=to_time(self.get_clock().now().nanoseconds),
            )
        )


def main() -> None:
    run(Labeler)


if __name__ == "__main__":
    main()
