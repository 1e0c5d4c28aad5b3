"""sim_robot: the MuJoCo ALOHA behind the robot's topics.

Publishes ``/follower_left/joint_states`` and ``/follower_right/joint_states`` (ALOHA names,
grippers 0 closed .. 1 open), the cube pose on ``/sim/object_pose``, ``/sim/status`` and
optionally camera images; takes 14-D targets on ``/action``. The simulation is in lockstep with
its controller: each ``/action`` message advances physics by one 1/50 s control step and the
new state is published, so the control rate is whoever drives it (the scripted teleop publishes
at ``control_hz * real_time_factor``). ``~/reset`` picks task and seed; with ``teleop`` the
scripted expert's actions are published on ``/action``, the topic a teleoperator would use, so
demonstrations are recorded through the real topic path. ``~/check_success`` reports the task's
physics success check.

``clock: realtime`` makes it run like a robot instead: physics free-runs at ``control_hz`` on
the wall clock, states are published every tick (wall-clock stamps) whether or not actions
arrive, the latest ``/action`` is held, ticks the process was too late for are still
simulated and counted as missed (/diagnostics ``missed_ticks``), and cameras publish at
``camera_hz`` (``image_height`` x ``image_width``; ALOHA: 480x640 at 30 Hz). A scripted teleop
then plays one expert action per tick. Lockstep stays the default (deterministic tests).
"""

from __future__ import annotations

import threading
import time

import numpy as np
from athena_msgs.msg import SimStatus
from athena_msgs.srv import ResetSim
from geometry_msgs.msg import PoseStamped
from rclpy.node import Node
from sensor_msgs.msg import Image, JointState
from std_srvs.srv import Trigger

from athena_ros.nodes.common import (
    CONTROL,
    Diagnostics,
    ReplyCache,
    action_from_msg,
    action_msg,
    arm_msgs,
    run,
    to_time,
)
from athena_ros.sim import TASKS, AlohaSim, Observation
from athena_ros.sim.dataset import run_expert

CAMERAS = ("cam_high", "cam_left_wrist", "cam_right_wrist")


class SimRobot(Node):
    def __init__(self) -> None:
        super().__init__("sim_robot")
        self.control_hz = float(self.declare_parameter("control_hz", 50.0).value)
        self.real_time_factor = float(self.declare_parameter("real_time_factor", 1.0).value)
        task = self.declare_parameter("task", "transfer_cube").value
        seed = int(self.declare_parameter("seed", 0).value)
        self.publish_images = bool(self.declare_parameter("publish_images", False).value)
        self.clock = self.declare_parameter("clock", "lockstep").value
        self.camera_hz = float(self.declare_parameter("camera_hz", 30.0).value)
        size = (int(self.declare_parameter("image_height", 240).value),
                int(self.declare_parameter("image_width", 320).value))
        if self.clock not in ("lockstep", "realtime"):
            raise ValueError(f"clock must be lockstep or realtime, got {self.clock!r}")
        left = self.declare_parameter("left_joint_states", "/follower_left/joint_states").value
        right = self.declare_parameter("right_joint_states", "/follower_right/joint_states").value
        action = self.declare_parameter("action_topic", "/action").value
        pose = self.declare_parameter("object_pose_topic", "/sim/object_pose").value
        # A scripted teleop starts once /action has this many subscribers (this node and the
        # recorder), at most teleop_wait_s after the reset: messages published before a
        # subscriber is matched never reach it.
        self.teleop_subscribers = int(self.declare_parameter("teleop_subscribers", 2).value)
        self.teleop_wait_s = float(self.declare_parameter("teleop_wait_s", 5.0).value)
        if self.real_time_factor <= 0:
            raise ValueError("real_time_factor must be positive")

        self.sim = AlohaSim(render=self.publish_images, image_size=size)
        self.diagnostics = Diagnostics(self)
        self._lock = threading.Lock()
        self.pub_left = self.create_publisher(JointState, left, CONTROL)
        self.pub_right = self.create_publisher(JointState, right, CONTROL)
        self.pub_pose = self.create_publisher(PoseStamped, pose, CONTROL)
        self.pub_action = self.create_publisher(JointState, action, CONTROL)
        self.pub_status = self.create_publisher(SimStatus, "/sim/status", CONTROL)
        self.pub_images = {
            cam: self.create_publisher(Image, f"/{cam}/camera/color/image_rect_raw", 5)
            for cam in (CAMERAS if self.publish_images else ())
        }
        self.create_subscription(JointState, action, self._on_action, CONTROL)
        # A retried reset (its reply lost) must not restart a teleop replay being recorded.
        self.create_service(ResetSim, "~/reset", ReplyCache(
            lambda r: r.request_id, logger=self.get_logger()).wrap(self._reset))
        self.create_service(Trigger, "~/check_success", self._check_success)
        self.create_timer(0.5, self._refresh_matched)
        self.teleop_actions: np.ndarray | None = None
        self.teleop_executed: np.ndarray | None = None
        self.teleop_next = 0
        self.seed = seed
        self._teleop_timer = None  # runs only while a scripted teleop replay is active
        self.held: np.ndarray | None = None  # realtime: the latest action, applied every tick
        self.ticks = self.missed_ticks = self.actions_received = 0
        self._next_camera = 0.0
        self._reset_to(task, seed, None)
        if self.clock == "realtime":
            self._t0 = time.monotonic()
            self.create_timer(1.0 / self.control_hz, self._tick)
        self.get_logger().info(
            f"simulating {task} (seed {seed}); "
            + ("lockstep on /action" if self.clock == "lockstep"
               else f"realtime at {self.control_hz:g} Hz, cameras at {self.camera_hz:g} Hz")
        )

    # ---- services --------------------------------------------------------------------
    def _reset(self, request: ResetSim.Request, response: ResetSim.Response):
        if request.task not in TASKS:
            reason = f"unknown task {request.task!r}; known: {sorted(TASKS)}"
            self.diagnostics.reject(f"reset: {reason}")
            response.success, response.message = False, reason
            return response
        actions = executed = None
        if request.teleop:
            try:
                expert = run_expert(request.task, int(request.seed), request.defect or "clean")
            except ValueError as exc:
                self.diagnostics.reject(f"reset: {exc}")
                response.success, response.message = False, str(exc)
                return response
            actions, executed = expert.actions, expert.executed
        self._reset_to(request.task, int(request.seed), actions, executed)
        response.success = True
        response.steps = 0 if actions is None else len(actions)
        response.message = f"reset to {request.task} seed {request.seed}"
        return response

    def _check_success(self, request: Trigger.Request, response: Trigger.Response):
        with self._lock:
            response.success = bool(self.sim.success())
            response.message = f"{self.sim.task} after {self.sim.steps} steps"
        return response

    # ---- stepping --------------------------------------------------------------------
    def _reset_to(self, task: str, seed: int, teleop_actions: np.ndarray | None,
                  executed: np.ndarray | None = None) -> None:
        with self._lock:
            self.seed = seed
            obs = self.sim.reset(task, seed)
            self.teleop_actions = teleop_actions
            self.teleop_executed = executed
            self.teleop_next = 0
            self._teleop_reset_at = time.monotonic()
            self.held = obs.qpos.copy()
            self._publish(obs)
            if teleop_actions is not None and self.clock == "lockstep":
                if self._teleop_timer is None:
                    period = 1.0 / (self.control_hz * self.real_time_factor)
                    self._teleop_timer = self.create_timer(period, self._teleop_tick)
                else:
                    self._teleop_timer.reset()

    def _on_action(self, msg: JointState) -> None:
        try:
            action = action_from_msg(msg)
        except ValueError as exc:
            self.diagnostics.reject(f"/action: {exc}")
            return
        with self._lock:
            self.actions_received += 1
            if self.clock == "realtime":
                if self.teleop_actions is None or self.sim.steps >= len(self.teleop_actions):
                    self.held = action  # applied from the next tick on
                return
            executed = self.teleop_executed
            if executed is not None and self.sim.steps < len(executed):
                # A miscalibrated leader arm (the jitter defect): /action carries its reading,
                # the follower tracks the true leader pose.
                action = executed[self.sim.steps]
            obs = self.sim.step(action)
            self._publish(obs)

    def _teleop_tick(self) -> None:
        with self._lock:
            actions = self.teleop_actions
            if actions is None or self.teleop_next >= len(actions):
                self._teleop_timer.cancel()
                return
            # Publish the next expert action only once the previous one has been applied.
            if self.sim.steps != self.teleop_next:
                return
            if self.teleop_next == 0 and not self._teleop_ready():
                return
            stamp = self._stamp_ns()
            action = actions[self.teleop_next]
            self.teleop_next += 1
        self.pub_action.publish(action_msg(action, stamp))

    def _teleop_ready(self) -> bool:
        """Teleop may start: /action is subscribed enough, or waiting for that timed out."""
        return (self.sim.steps > 0
                or self.pub_action.get_subscription_count() >= self.teleop_subscribers
                or time.monotonic() - self._teleop_reset_at >= self.teleop_wait_s)

    def _tick(self) -> None:
        """One wall-clock control period: every tick due since the last one is simulated (the
        robot does not wait); all but one of them were missed by this process."""
        due = int((time.monotonic() - self._t0) * self.control_hz) + 1 - self.ticks
        if due <= 0:
            return
        self.missed_ticks += due - 1
        with self._lock:
            obs = None
            for _ in range(due):
                self.ticks += 1
                action, applied = self.held, self.held
                actions = self.teleop_actions
                if actions is not None and self.sim.steps < len(actions) and self._teleop_ready():
                    k = self.sim.steps
                    action = actions[k]
                    executed = self.teleop_executed
                    applied = executed[k] if executed is not None else action
                    self.held = applied
                    self.pub_action.publish(action_msg(action, self._stamp_ns()))
                obs = self.sim.step(applied)
            self._publish(obs)

    def _stamp_ns(self) -> int:
        if self.clock == "realtime":
            return time.time_ns()
        return round(self.sim.steps * 1e9 / self.control_hz)

    def _publish(self, obs: Observation) -> None:
        stamp = self._stamp_ns()
        left, right = arm_msgs(obs.qpos, obs.qvel, stamp)
        pose = PoseStamped()
        pose.header.stamp, pose.header.frame_id = to_time(stamp), "world"
        p = obs.object_pose
        pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = map(float, p[:3])
        o = pose.pose.orientation
        o.w, o.x, o.y, o.z = map(float, p[3:7])
        self.pub_left.publish(left)
        self.pub_right.publish(right)
        self.pub_pose.publish(pose)
        actions = self.teleop_actions
        active = actions is not None and self.sim.steps < len(actions)
        self.pub_status.publish(
            SimStatus(
                stamp=to_time(stamp), task=self.sim.task, seed=self.seed, step=self.sim.steps,
                teleop_active=active, teleop_steps=0 if actions is None else len(actions),
                success=bool(self.sim.success()),
            )
        )
        cameras_due = self.clock == "lockstep" or time.monotonic() >= self._next_camera
        if self.clock == "realtime" and cameras_due:
            self._next_camera = max(self._next_camera + 1.0 / self.camera_hz,
                                    time.monotonic() - 0.5 / self.camera_hz)
        for cam, pub in (self.pub_images if cameras_due else {}).items():
            pixels = self.sim.render(cam)
            image = Image(
                height=pixels.shape[0], width=pixels.shape[1], encoding="rgb8",
                step=pixels.shape[1] * 3, data=pixels.tobytes(),
            )
            image.header.stamp, image.header.frame_id = to_time(stamp), cam
            pub.publish(image)
        self.diagnostics.values = {
            "task": self.sim.task, "seed": self.seed, "step": self.sim.steps, "clock": self.clock,
            "ticks": self.ticks, "missed_ticks": self.missed_ticks,
            "actions_received": self.actions_received, **self.matched(),
        }

    def matched(self) -> dict[str, int]:
        """Subscriptions each control publisher has matched (``subscribers <topic>``): a
        client waits for the recorder's before a teleop, or its first messages go to nobody
        (discovery between processes can take seconds on a loaded machine)."""
        return {f"subscribers {p.topic_name}": p.get_subscription_count()
                for p in (self.pub_left, self.pub_right, self.pub_pose, self.pub_action)}

    def _refresh_matched(self) -> None:
        self.diagnostics.values = {**self.diagnostics.values, **self.matched()}


def main() -> None:
    # One thread: the EGL context of the renderer is current in the thread that made it.
    run(SimRobot, threads=1)


if __name__ == "__main__":
    main()
