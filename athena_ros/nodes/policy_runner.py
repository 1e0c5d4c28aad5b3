"""policy_runner: drives the robot with the newest policy checkpoint and records rollouts.

For each task, ``rollouts_per_task`` times: open a rollout episode (``recorder/start_episode``),
reset the simulator to a fresh seed, then in closed loop take the robot's observation from its
topics as the checkpoint's observation spec names it (both follower joint states, the object
pose if the spec has it, matched by stamp; each camera's newest frame at or before that
stamp, at most the spec's tolerance older, matched by the rule the bag reader synchronizes
recordings with (:class:`athena_ros.episodes.observation.FrameBuffer`), decoded and resized as
in training), act with receding-horizon chunks
(:class:`athena_ros.policy.rollout.ChunkExecutor`), publish ``/action``; after the
task's step budget close the episode and send the simulator's success check as an automatic
label on ``/athena/rollout_labels``. ``~/run_rollouts`` starts a round (one already running,
it says so and succeeds: a retried call is harmless); a ``PolicyUpdate`` switches the
checkpoint for the next rollout.

``clock: realtime`` (with sim_robot's realtime clock, or a robot): a control loop publishes one
action per wall-clock tick at ``control_hz`` from the current chunk while the next chunk is
sampled on another thread from the latest state (:meth:`ChunkExecutor.sample`),
``lead_ticks`` before the current one runs out (inference off the control path). A tick
without a fresh action repeats the last one and counts as missed; inference latency and
missed/late ticks go to /diagnostics and the log. ``adapter`` (a plug-in) runs the user's
policy instead of ours through its ``act`` (:class:`athena_ros.policy.rollout.AdapterExecutor`).
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from athena_msgs.msg import PolicyUpdate, RolloutLabel
from athena_msgs.srv import ResetSim, StartEpisode, StopEpisode
from geometry_msgs.msg import PoseStamped
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.node import Node
from sensor_msgs.msg import CompressedImage, Image, JointState
from std_srvs.srv import Trigger

from athena_ros.episodes.errors import EpisodeError
from athena_ros.episodes.observation import (
    COMPRESSED_IMAGE_TYPE,
    IMAGE_TYPE,
    FrameBuffer,
    ObservationSpec,
    camera_name,
    decode_image,
    image_stack,
    state_vector,
)
from athena_ros.episodes.topics import LEFT_JOINT_NAMES, RIGHT_JOINT_NAMES
from athena_ros.nodes.common import (
    CONTROL,
    LATCHED,
    Diagnostics,
    action_msg,
    call_service,
    run,
    to_ns,
)

#: Camera topics of sim_robot (and of the Interbotix stack's RealSense drivers).
CAMERA_TOPICS = [f"/{c}/camera/color/image_rect_raw"
                 for c in ("cam_high", "cam_low", "cam_left_wrist", "cam_right_wrist")]


def _arm(msg: JointState, names: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    index = {n: i for i, n in enumerate(msg.name)}
    if sorted(index) != sorted(names) or len(msg.position) != len(names):
        raise ValueError(f"joint state must name {names} with one position each")
    order = [index[n] for n in names]
    velocity = np.asarray(msg.velocity) if len(msg.velocity) == len(names) else np.zeros(7)
    return np.asarray(msg.position)[order], velocity[order]


class PolicyRunner(Node):
    def __init__(self, **node_options: Any) -> None:
        super().__init__("policy_runner", **node_options)
        self.checkpoint = self.declare_parameter("checkpoint", "bags/sim_demo_policy").value
        self.tasks = list(self.declare_parameter("tasks", ["lift_right", "lift_left"]).value)
        self.rollouts_per_task = int(self.declare_parameter("rollouts_per_task", 5).value)
        self.seed = int(self.declare_parameter("seed", 500).value)
        self.max_steps = int(self.declare_parameter("max_steps", 0).value)  # 0: the task's
        self.state_timeout = float(self.declare_parameter("state_timeout_s", 5.0).value)
        self.run_on_start = bool(self.declare_parameter("run_on_start", False).value)
        self.clock = self.declare_parameter("clock", "lockstep").value
        self.control_hz = float(self.declare_parameter("control_hz", 50.0).value)
        self.lead_ticks = int(self.declare_parameter("lead_ticks", 4).value)
        self.threads = int(self.declare_parameter("threads", 1).value)
        self.adapter = str(self.declare_parameter("adapter", "").value)  # "": our policy
        if self.adapter:  # a plug-in that cannot be found stops the node here
            from athena_ros.influence.plugins import resolve_factory

            resolve_factory(self.adapter)
        if self.clock not in ("lockstep", "realtime"):
            raise ValueError(f"clock must be lockstep or realtime, got {self.clock!r}")
        self.timing: dict[str, float] = {}
        # topics of the cameras a vision policy may observe (``.../compressed``: CompressedImage)
        camera_topics = list(self.declare_parameter("camera_topics", CAMERA_TOPICS).value)
        labels = self.declare_parameter("labels_topic", "/athena/rollout_labels").value
        updates = self.declare_parameter("update_topic", "/athena/policy_updates").value
        self.diagnostics = Diagnostics(self)
        clients = ReentrantCallbackGroup()
        topics = MutuallyExclusiveCallbackGroup()
        self.start_client = self.create_client(
            StartEpisode, "/recorder/start_episode", callback_group=clients)
        self.stop_client = self.create_client(
            StopEpisode, "/recorder/stop_episode", callback_group=clients)
        self.reset_client = self.create_client(
            ResetSim, "/sim_robot/reset", callback_group=clients)
        self.success_client = self.create_client(
            Trigger, "/sim_robot/check_success", callback_group=clients)
        self.actions = self.create_publisher(JointState, "/action", CONTROL)
        self.labels = self.create_publisher(RolloutLabel, labels, 50)
        self._parts: dict[int, dict[str, object]] = {}
        self._state: tuple[int, np.ndarray, np.ndarray | None] | None = None
        self._pending: tuple[int, np.ndarray] | None = None  # state waiting for its images
        self._frames = FrameBuffer()  # camera -> its last (type, msg), matched by stamp
        self._cameras = {camera_name(t): t for t in camera_topics}
        self.spec: ObservationSpec | None = None  # the loaded checkpoint's
        self._new_state = threading.Condition()
        for topic, kind, key in (
            ("/follower_left/joint_states", JointState, "left"),
            ("/follower_right/joint_states", JointState, "right"),
            ("/sim/object_pose", PoseStamped, "pose"),
        ):
            self.create_subscription(
                kind, topic, lambda m, k=key: self._on_state(k, m), CONTROL, callback_group=topics
            )
        for name, topic in self._cameras.items():
            compressed = topic.endswith("compressed")
            self.create_subscription(
                CompressedImage if compressed else Image, topic,
                lambda m, n=name, c=compressed: self._on_image(n, c, m), 5,
                callback_group=topics,
            )
        self.create_subscription(PolicyUpdate, updates, self._on_update, LATCHED)
        self.create_service(Trigger, "~/run_rollouts", self._on_run, callback_group=clients)
        self._worker: threading.Thread | None = None
        self.policy = None
        self.completed = 0
        if self.run_on_start:
            self._start_round()

    # ---- inputs ----------------------------------------------------------------------
    def _on_image(self, name: str, compressed: bool, msg) -> None:
        spec = self.spec
        if spec is None or name not in spec.cameras:
            return
        kind = COMPRESSED_IMAGE_TYPE if compressed else IMAGE_TYPE
        with self._new_state:
            self._frames.add(name, to_ns(msg.header.stamp), (kind, msg))
            self._complete()

    def _frame_age(self, stamp: int, frames: list[tuple[str, Any]]) -> None:
        """Log the age of the camera frames acted on (from the wall clock on a live robot, from
        the state's stamp in lockstep); warn when older than one control period."""
        now = time.time_ns() if self.clock == "realtime" else stamp
        age_ms = max(now - to_ns(msg.header.stamp) for _, msg in frames) / 1e6
        self.timing["camera_frame_age_ms"] = round(age_ms, 1)
        if age_ms > 1e3 / self.control_hz:
            self.get_logger().warning(
                f"acting on camera frames {age_ms:.0f} ms old (control period "
                f"{1e3 / self.control_hz:g} ms): the cameras' DDS transport? run `athena-ros "
                "doctor`", throttle_duration_sec=5.0)

    def _complete(self) -> None:
        """Publish the pending state once every camera has a frame within the tolerance
        (caller holds ``_new_state``)."""
        spec = self.spec
        if self._pending is None or spec is None:
            return
        stamp, obs = self._pending
        frames = self._frames.at(spec.cameras, stamp, int(spec.tolerance_ms * 1e6))
        if frames is None:
            return
        self._pending = None
        images = None
        if frames:
            self._frame_age(stamp, frames)
            try:
                images = image_stack({
                    c: decode_image(msg, kind, self._cameras[c], spec.image_size)[None]
                    for c, (kind, msg) in zip(spec.cameras, frames, strict=True)
                }, spec, "live cameras")[0]
            except EpisodeError as exc:
                self.diagnostics.reject(f"camera image: {exc}")
                return
        self._state = (stamp, obs, images)
        self._new_state.notify_all()

    def _on_state(self, key: str, msg) -> None:
        stamp = to_ns(msg.header.stamp)
        parts = self._parts.setdefault(stamp, {})
        parts[key] = msg
        needs_pose = self.spec is None or self.spec.object_pose
        if not {"left", "right"} <= parts.keys() or (needs_pose and "pose" not in parts):
            return
        del self._parts[stamp]
        for old in [s for s in self._parts if s < stamp]:
            del self._parts[old]
        try:
            ql, vl = _arm(parts["left"], LEFT_JOINT_NAMES)
            qr, vr = _arm(parts["right"], RIGHT_JOINT_NAMES)
        except ValueError as exc:
            self.diagnostics.reject(f"joint states: {exc}")
            return
        pose = None
        if "pose" in parts:
            p = parts["pose"].pose
            pose = np.array([p.position.x, p.position.y, p.position.z,
                             p.orientation.w, p.orientation.x, p.orientation.y, p.orientation.z])
        spec = self.spec or ObservationSpec()
        obs = state_vector(np.concatenate([ql, qr]), np.concatenate([vl, vr]), pose, spec,
                           "live state")
        with self._new_state:
            self._pending = (stamp, obs)
            self._complete()

    def _on_update(self, msg: PolicyUpdate) -> None:
        self.get_logger().info(f"switching to checkpoint {msg.checkpoint_path}")
        self.checkpoint = msg.checkpoint_path
        self.policy = None  # loaded before the next rollout

    def _on_run(self, request: Trigger.Request, response: Trigger.Response):
        # Idempotent, so that a client may retry a call whose reply was lost: the answer is
        # that a round is running, whether this call started it or an earlier one did.
        started = self._start_round()
        response.success = True
        response.message = (
            f"running {self.rollouts_per_task} rollouts of {self.tasks}" if started
            else "a round of rollouts is already running"
        )
        return response

    # ---- rollouts --------------------------------------------------------------------
    def _start_round(self) -> bool:
        if self._worker is not None and self._worker.is_alive():
            return False
        self._worker = threading.Thread(target=self._round, daemon=True)
        self._worker.start()
        return True

    def _round(self) -> None:
        try:
            total = len(self.tasks) * self.rollouts_per_task
            for i, task in enumerate(self.tasks):
                for k in range(self.rollouts_per_task):
                    done = i * self.rollouts_per_task + k
                    self.diagnostics.message = f"rollout {done + 1}/{total}: {task}"
                    self._rollout(task, self.seed + k)
            self.diagnostics.message = f"{total} rollouts done"
        except (RuntimeError, ValueError, OSError) as exc:
            self.diagnostics.reject(f"rollouts stopped: {exc}")
            self.get_logger().error(f"rollouts stopped: {exc}")

    def _call(self, client, request, timeout_s: float = 15.0):
        """The answer of ``client``'s service (the executor spins on the main thread); a
        :class:`ServiceCallError` naming the service if it does not come."""
        return call_service(client, request, timeout_s=timeout_s, wait_s=10.0,
                            logger=self.get_logger())

    def _wait_state(self, after: int) -> tuple[int, np.ndarray, np.ndarray | None]:
        with self._new_state:
            ok = self._new_state.wait_for(
                lambda: self._state is not None and self._state[0] > after, self.state_timeout
            )
            if not ok:
                what = ", ".join(("state", *(self.spec.cameras if self.spec else ())))
                raise RuntimeError(f"no robot observation ({what}) newer than {after} ns")
            return self._state

    def _load(self) -> tuple[Any, ObservationSpec]:
        """The policy of ``checkpoint`` (ours, or the plug-in's adapter) and what it observes."""
        from athena_ros.influence.plugins import load_actor
        from athena_ros.policy.checkpoint import load_policy
        from athena_ros.policy.rollout import adapter_spec

        if self.adapter:
            actor = load_actor(self.adapter, self.checkpoint)
            return actor, adapter_spec(actor)
        policy = load_policy(Path(self.checkpoint))
        return policy, policy.config.observation

    def _rollout(self, task: str, seed: int) -> None:
        from athena_ros.policy.rollout import AdapterExecutor, ChunkExecutor
        from athena_ros.sim import TASKS

        if self.policy is None:
            import torch

            # One intra-op thread: more only contend with the executor's threads here.
            torch.set_num_threads(max(1, self.threads))
            policy, spec = self._load()
            if missing := [c for c in spec.cameras if c not in self._cameras]:
                raise RuntimeError(f"the policy observes camera(s) {missing}; camera_topics "
                                   f"has {sorted(self._cameras)}")
            self.policy, self.spec = policy, spec
            plugin = f" (plug-in {self.adapter}, {type(policy).__name__}.act)" * bool(self.adapter)
            self.get_logger().info(f"loaded policy {self.checkpoint}{plugin}; observing "
                                   f"{spec.describe()}")
        started = self._call(self.start_client, StartEpisode.Request(task=task, kind="rollout"))
        if not started.success:
            raise RuntimeError(f"recorder refused the rollout: {started.message}")
        with self._new_state:
            self._state = self._pending = None
            self._frames.clear()
        reset = self._call(self.reset_client, ResetSim.Request(task=task, seed=seed))
        if not reset.success:
            raise RuntimeError(f"sim refused the reset: {reset.message}")
        executor = (AdapterExecutor if self.adapter else ChunkExecutor)(self.policy, task, seed)
        steps = self.max_steps or TASKS[task].max_steps
        if self.clock == "realtime":
            # The robot's state after the last action before the episode stops: else an
            # action after the last state (the robot missed ticks under load) is trimmed.
            self._wait_state(self._drive_realtime(executor, steps))
        else:
            stamp = -1
            for _ in range(steps):
                stamp, obs, images = self._wait_state(stamp)
                self.actions.publish(action_msg(executor.act(obs, images), stamp))
            self._wait_state(stamp)  # the state after the last action
        stopped = self._call(self.stop_client, StopEpisode.Request(episode_id=started.episode_id),
                             timeout_s=40.0)
        if not stopped.success:
            raise RuntimeError(f"recorder could not save {started.episode_id}: {stopped.message}")
        success = self._call(self.success_client, Trigger.Request()).success
        label = RolloutLabel(
            episode_id=started.episode_id, success=success, source=RolloutLabel.SOURCE_AUTO,
            stamp=self.get_clock().now().to_msg(), note="simulator success check",
        )
        self.labels.publish(label)
        self.completed += 1
        self.diagnostics.values = {"rollouts_completed": self.completed, **self.timing}
        self.get_logger().info(
            f"rollout {started.episode_id} ({task}, seed {seed}): "
            + ("success" if success else "failure")
        )

    def _drive_realtime(self, executor, steps: int) -> int:
        """``steps`` wall-clock ticks; chunks sampled on a thread from the latest state.
        Returns the stamp of the last action."""
        period = 1.0 / self.control_hz
        latencies: list[float] = []
        result: list = []  # (tick the chunk starts at, chunk) once ready

        def infer(obs: np.ndarray, images: np.ndarray | None, tick: int) -> None:
            t = time.perf_counter()
            chunk = executor.sample(obs, images)
            latencies.append(time.perf_counter() - t)
            result.append((tick, chunk))

        _, obs, images = self._wait_state(-1)
        infer(obs, images, 0)  # the first chunk before the clock starts (the robot holds its pose)
        worker: threading.Thread | None = None
        chunk_t0, chunk = result.pop()
        last = chunk[0]
        missed = late = 0
        stamp = time.time_ns()
        start = time.monotonic()
        for tick in range(steps):
            wait = start + tick * period - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            elif -wait > period:
                late += 1
            if result:
                chunk_t0, chunk = result.pop()
            idx = tick - chunk_t0
            if (worker is None or not worker.is_alive()) and not result and (
                    idx >= executor.execute - self.lead_ticks):
                _, obs, images = self._state
                worker = threading.Thread(target=infer, args=(obs, images, tick), daemon=True)
                worker.start()
            if idx < len(chunk):
                last = chunk[idx]
            else:
                missed += 1  # no fresh action this tick: the last one is repeated
            stamp = time.time_ns()
            self.actions.publish(action_msg(last, stamp))
        if worker is not None:
            worker.join()
        self.timing = {
            "inference_ms_mean": round(1e3 * float(np.mean(latencies)), 1),
            "inference_ms_max": round(1e3 * float(np.max(latencies)), 1),
            "missed_ticks": missed, "late_ticks": late, "ticks": steps,
        }
        self.get_logger().info(f"realtime rollout: {self.timing}")
        return stamp


def main() -> None:
    # One executor thread besides the rollout worker: more threads only take the GIL from
    # the worker between its torch calls and slow the control loop.
    run(PolicyRunner, threads=1)


if __name__ == "__main__":
    main()
