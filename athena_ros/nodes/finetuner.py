"""finetuner: trains the policy on the retained demos of each ``CurationResult``.

Every kept id must be a demo of the result's dataset under ``bag_root``, or the result is
refused (logged, on ``/diagnostics``) and nothing is trained. Training runs on a worker thread
(:func:`athena_ros.policy.train.train_policy`), from scratch or warm-started from
``base_checkpoint`` (its weights and optimizer state, for ``steps`` more steps); the checkpoint
is announced on ``/athena/policy_updates``. Bags of other recording tools are read through
the ``mapping`` parameter (``task`` for bags that name none); the policy observes ``obs``
(as ``athena-ros train --obs``), by default what ``base_checkpoint`` observes.
"""

from __future__ import annotations

import shutil
import threading
import time
from pathlib import Path

from athena_msgs.msg import CurationResult, PolicyUpdate
from diagnostic_msgs.msg import DiagnosticStatus
from rclpy.node import Node

from athena_ros.curation.job import checkpoint_id
from athena_ros.episodes import facts as F
from athena_ros.episodes.errors import EpisodeError
from athena_ros.episodes.ids import InvalidNameError, validate_name
from athena_ros.episodes.mapping import load_mapping
from athena_ros.episodes.observation import ObservationSpec, default_spec
from athena_ros.episodes.reader import list_episodes, load_episodes
from athena_ros.nodes.common import LATCHED, Diagnostics, bound_work, run


class Finetuner(Node):
    def __init__(self) -> None:
        super().__init__("finetuner")
        self.bag_root = Path(self.declare_parameter("bag_root", "bags").value)
        self.checkpoint_root = Path(
            self.declare_parameter("checkpoint_root", "bags/checkpoints").value
        )
        self.init = self.declare_parameter("init", "scratch").value
        self.base_checkpoint = self.declare_parameter("base_checkpoint", "").value
        self.preset = self.declare_parameter("preset", "small").value
        self.steps = int(self.declare_parameter("steps", 6000).value)
        self.batch_size = int(self.declare_parameter("batch_size", 256).value)
        self.seed = int(self.declare_parameter("seed", 0).value)
        mapping = self.declare_parameter("mapping", "").value  # "": our own topics
        self.task = self.declare_parameter("task", "").value or None
        self.obs = self.declare_parameter("obs", "").value  # "": base_checkpoint's, else state
        self.image_size = self.declare_parameter("image_size", "24x32").value
        try:
            self.mapping = load_mapping(mapping)
        except ValueError as exc:  # a mapping that cannot be found stops the node here
            self.get_logger().fatal(f"parameter mapping: {exc}")
            raise SystemExit(2) from None
        result_topic = self.declare_parameter("result_topic", "/athena/retained_demos").value
        update_topic = self.declare_parameter("update_topic", "/athena/policy_updates").value
        if self.init not in ("scratch", "warm_start"):
            raise ValueError(f"init must be scratch or warm_start, got {self.init!r}")
        if self.init == "warm_start" and not self.base_checkpoint:
            raise ValueError("init warm_start needs base_checkpoint")
        self.diagnostics = Diagnostics(self)
        self.diagnostics.values = {"state": "idle"}
        self.updates = self.create_publisher(PolicyUpdate, update_topic, LATCHED)
        self.create_subscription(CurationResult, result_topic, self._on_result, LATCHED)
        self._worker: threading.Thread | None = None
        self._pending: CurationResult | None = None
        self._lock = threading.Lock()
        self.threads, self.nice = bound_work(self)  # threads, nice (imports torch)
        self.get_logger().info(f"fine-tuning on {result_topic} ({self.init}, {self.steps} steps)")

    def _on_result(self, msg: CurationResult) -> None:
        try:
            self._validate(msg)
        except (ValueError, InvalidNameError, EpisodeError) as exc:
            self.diagnostics.reject(f"CurationResult of {msg.dataset!r}: {exc}")
            return
        with self._lock:
            if self._worker is not None and self._worker.is_alive():
                self._pending = msg  # the newest result is trained next
                self.get_logger().info("training in progress; the new result is queued")
                return
            self._worker = threading.Thread(target=self._work, args=(msg,), daemon=True)
            self._worker.start()

    def _validate(self, msg: CurationResult) -> None:
        dataset = self.bag_root / validate_name(msg.dataset, "dataset")
        kept = [d.episode_id for d in msg.demos if d.kept]
        if not kept:
            raise ValueError("no demo is kept")
        catalog = {i.episode_id: i for i in list_episodes(dataset)}
        unknown = [e for e in kept if e not in catalog]
        not_demos = [e for e in kept if e in catalog and catalog[e].kind != F.KIND_DEMO]
        if unknown:
            raise ValueError(f"kept ids not in {dataset}: {unknown[:5]}")
        if not_demos:
            raise ValueError(f"kept ids that are not demos: {not_demos[:5]}")

    def _spec(self) -> ObservationSpec:
        """What a policy trained from scratch observes (parameters ``obs``, ``image_size``)."""
        if self.obs:
            h, w = (int(v) for v in self.image_size.lower().split("x"))
            return ObservationSpec.parse(self.obs, self.mapping.cameras,
                                         bool(self.mapping.object_pose), (h, w))
        if self.base_checkpoint:
            from athena_ros.policy.checkpoint import read_spec

            return read_spec(self.base_checkpoint)
        return default_spec(bool(self.mapping.object_pose))

    def _work(self, msg: CurationResult) -> None:
        while msg is not None:
            self._train(msg)
            with self._lock:
                msg, self._pending = self._pending, None

    def _train(self, msg: CurationResult) -> None:
        from athena_ros.policy.checkpoint import read_config, read_policy_config
        from athena_ros.policy.config import PRESETS, PolicyConfig, TrainConfig
        from athena_ros.policy.train import train_policy

        kept = [d.episode_id for d in msg.demos if d.kept]
        d = self.diagnostics
        d.values = {"state": "training", "dataset": msg.dataset, "demos": len(kept)}
        d.message = f"training on {len(kept)} retained demos of {msg.dataset}"
        d.publish()
        self.get_logger().info(d.message)
        out = self.checkpoint_root / (
            f"{msg.dataset}-{msg.method}-r{msg.ratio:g}-{time.strftime('%Y%m%dT%H%M%S')}"
        )
        try:
            steps = self.steps
            if self.init == "warm_start":
                shutil.copytree(self.base_checkpoint, out)
                steps += int(read_config(out)["step"])
                policy_cfg = read_policy_config(out)
            else:
                policy_cfg = PolicyConfig(**PRESETS[self.preset], observation=self._spec())
            episodes, bad = load_episodes(self.bag_root / msg.dataset, kept, kind=F.KIND_DEMO,
                                          mapping=self.mapping, task=self.task,
                                          spec=policy_cfg.observation)
            if bad:
                raise EpisodeError(f"unreadable retained demos: {[b.error for b in bad][:3]}")
            train_cfg = TrainConfig(
                steps=steps, batch_size=self.batch_size, seed=self.seed, threads=self.threads
            )
            train_policy(episodes, out, policy_cfg, train_cfg,
                         resume=self.init == "warm_start", progress=False)
            config = read_config(out)
        except (EpisodeError, OSError, ValueError, KeyError, RuntimeError) as exc:
            d.level, d.message = DiagnosticStatus.ERROR, f"training failed: {exc}"
            d.values = {"state": "failed", "dataset": msg.dataset}
            d.publish()
            self.get_logger().error(d.message)
            return
        update = PolicyUpdate(
            checkpoint_path=str(out.resolve()), checkpoint_id=checkpoint_id(out),
            dataset=msg.dataset, trained_on_all=False, retained_ids=sorted(kept),
            curation_method=msg.method, steps=int(config["step"]),
            final_loss=float(config["loss_ema"]),
        )
        update.header.stamp = self.get_clock().now().to_msg()
        self.updates.publish(update)
        d.level, d.message = DiagnosticStatus.OK, f"checkpoint {out}"
        d.values = {"state": "done", "checkpoint": str(out), "demos": len(kept)}
        d.publish()
        self.get_logger().info(
            f"saved {out} after {update.steps} steps (loss {update.final_loss:.4f})"
        )


def main() -> None:
    run(Finetuner)


if __name__ == "__main__":
    main()
