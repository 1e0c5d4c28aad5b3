"""``athena-ros loop``: one round of the on-robot curation loop in simulation.

Starts sim_robot, recorder, labeler, curator, finetuner and policy_runner as separate processes
(what a launch file does on a full ROS install), found through the ament index, and drives
them from a client node: demos by scripted teleop -> initial policy -> rollouts with automatic
labels -> curate -> fine-tune on the retained demos -> rollouts of the curated policy.

No node outlives the loop: SIGTERM and SIGHUP stop the round like SIGINT (every node started is
stopped), and each node gets the Linux parent-death signal (SIGTERM when the loop process dies,
even by SIGKILL).
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import os
import signal
import subprocess
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import rclpy
from ament_index_python.packages import get_package_prefix
from athena_msgs.msg import CurationResult, EpisodeEvent, PolicyUpdate, SimStatus
from athena_msgs.srv import Curate, ResetSim, StartEpisode, StopEpisode
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions
from std_srvs.srv import Trigger

from athena_ros.curation import methods
from athena_ros.nodes import loop_training
from athena_ros.nodes.common import CONTROL, LATCHED, call_service, events_qos, param_args
from athena_ros.nodes.loop_summary import success_change, summary, tally  # noqa: F401 (its API)

_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def die_with_parent() -> Callable[[], None] | None:
    """A ``preexec_fn`` that makes the child get SIGTERM when this process dies (Linux
    ``prctl(PR_SET_PDEATHSIG)``); None where prctl is not available."""
    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl  # resolved before the fork
    except (OSError, AttributeError):
        return None
    parent = os.getpid()

    def preexec() -> None:
        prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM))
        if os.getppid() != parent:  # the parent died before prctl took effect
            os._exit(1)

    return preexec


@contextlib.contextmanager
def stop_signals_interrupt() -> Iterator[None]:
    """SIGTERM and SIGHUP raise KeyboardInterrupt, as SIGINT does, while in the block (main
    thread only), so a `timeout`, systemd or CI stop unwinds through the nodes' shutdown."""
    def interrupt(signum, _frame) -> None:
        raise KeyboardInterrupt(signal.Signals(signum).name)

    previous = {s: signal.signal(s, interrupt) for s in (signal.SIGTERM, signal.SIGHUP)}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


@dataclass
class LoopConfig:
    bag_root: Path = Path("bags")
    dataset: str = "sim_demo"
    tasks: tuple[str, ...] = ("lift_right", "lift_left")
    demos_per_task: int = 6
    rollouts_per_task: int = 4
    method: str = methods.DEFAULT_METHOD
    ratio: float | None = None  # None: the method's pre-registered ratio (curation.methods)
    preset: str = "small"
    train_steps: int = 1500
    finetune_steps: int = 1500
    batch_size: int = 128  # of the initial training and the fine-tuning (10-min make demo)
    # where the initial policy starts (TrainRequest.init): scratch, base (the default
    # pretraining recipe's base, built first when not cached), a recipe YAML or a checkpoint
    init: str = "scratch"
    # where the curated policy starts: None the same as the initial one; warm_start: continue
    # the initial checkpoint; scratch
    finetune_init: str | None = None
    cache_dir: Path | None = None  # where bases are cached (None: ~/.cache/athena_ros/bases)
    real_time_factor: float = 20.0
    clock: str = "lockstep"  # or realtime: sim_robot and policy_runner on the wall clock
    seed: int = 0
    log_dir: Path = Path("build/loop_logs")
    obs: str = "state"  # what the policy observes (as train --obs); images: the sim's cameras
    image_size: tuple[int, int] = (24, 32)  # the policy's image size (rendered at twice that)
    mix: str | None = None  # defect mix YAML of the demos; None: config/sim_tasks.yaml
    # a plug-in policy instead of ours (its act runs, the curator scores with it), trained by
    # ``trainer`` (policy.external), the initial policy on every demo, the curated on the kept
    adapter: str = ""
    trainer: str = ""

    def train_request(self, curated: bool = False):
        """The :class:`~athena_ros.policy.request.TrainRequest` of the initial policy, or with
        ``curated`` of the curated one (the finetuner's parameters)."""
        from athena_ros.policy.request import TrainRequest

        init = self.init if not curated or self.finetune_init is None else self.finetune_init
        return TrainRequest.from_dict({
            "init": init, "preset": self.preset, "seed": self.seed,
            "steps": self.finetune_steps if curated else self.train_steps,
            "batch_size": self.batch_size, "obs": self.obs,
            "image_size": "x".join(str(v) for v in self.image_size)})

    def spec(self):
        """The observation spec of ``obs`` over our topic layout."""
        from athena_ros.episodes.mapping import ATHENA
        from athena_ros.episodes.observation import ObservationSpec

        return ObservationSpec.parse(self.obs, ATHENA.cameras, True, self.image_size)

    def rho(self) -> float:
        """The curation ratio: ``ratio``, else the method's pre-registered one."""
        return methods.resolve_ratio(self.method, self.ratio)


class CurationLoop:
    """The node processes and a client node that drives one round through them."""

    def __init__(self, cfg: LoopConfig, say=print) -> None:
        self.cfg = cfg
        self.say = say
        self.procs: dict[str, subprocess.Popen] = {}
        self.context = Context()
        self.state: dict = {"status": None, "events": [], "results": [], "updates": []}
        self.health: dict[str, str] = {}  # node -> latest /diagnostics message
        self.sim_values: dict[str, str] = {}  # sim_robot's latest /diagnostics values
        self.checkpoint = cfg.bag_root / f"{cfg.dataset}_policy"
        self.defects: dict[str, str] = {}  # demo id -> scripted defect (ground truth)
        self.start_point: Path | None = None  # where training starts (resolve_start)

    # ---- processes -------------------------------------------------------------------
    def start(self, name: str, **params) -> None:
        exe = Path(get_package_prefix("athena_ros")) / "lib" / "athena_ros" / name
        args = [str(exe), "--ros-args", *param_args(params)]
        self.cfg.log_dir.mkdir(parents=True, exist_ok=True)
        log = open(self.cfg.log_dir / f"{name}.log", "w")  # noqa: SIM115
        self.procs[name] = subprocess.Popen(
            args, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
            preexec_fn=die_with_parent(),
        )

    def __enter__(self) -> CurationLoop:
        # Signals stay Python's (KeyboardInterrupt), not rclpy's: __exit__ stops the nodes.
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node("athena_loop", context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        n, s = self.node, self.state
        n.create_subscription(SimStatus, "/sim/status", lambda m: s.update(status=m), CONTROL)
        n.create_subscription(EpisodeEvent, "/athena/episodes", s["events"].append, events_qos())
        n.create_subscription(CurationResult, "/athena/retained_demos", s["results"].append,
                              LATCHED)
        n.create_subscription(PolicyUpdate, "/athena/policy_updates", s["updates"].append,
                              LATCHED)
        n.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, 50)
        common = {"bag_root": str(self.cfg.bag_root), "dataset": self.cfg.dataset}
        try:
            self._start_robot(common)
            self.start("labeler", **common)
        except BaseException:
            self.__exit__()
            raise
        return self

    def _start_robot(self, common: dict[str, str]) -> None:
        """sim_robot and the recorder; with cameras, rendered, published and recorded (the
        policy resizes them)."""
        cameras = self.cfg.spec().cameras
        if not cameras:
            self.start("sim_robot", real_time_factor=self.cfg.real_time_factor,
                       clock=self.cfg.clock)
            self.start("recorder", **common)
            return
        from athena_ros.episodes.topics import IMAGE_TYPE
        from athena_ros.nodes.recorder import DEFAULT_TOPICS, DEFAULT_TYPES

        h, w = self.cfg.image_size
        self.start("sim_robot", real_time_factor=self.cfg.real_time_factor,
                   clock=self.cfg.clock, publish_images=True, image_height=2 * h,
                   image_width=2 * w)
        topics = [*DEFAULT_TOPICS, *(f"/{c}/camera/color/image_rect_raw" for c in cameras)]
        types = [*DEFAULT_TYPES, *[IMAGE_TYPE] * len(cameras)]
        self.start("recorder", topics=topics, types=types, qos=["reliable"] * len(topics),
                   **common)

    def __exit__(self, *exc) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        for proc in self.procs.values():
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)

    # ---- helpers ---------------------------------------------------------------------
    def _on_diagnostics(self, array: DiagnosticArray) -> None:
        for status in array.status:
            name = status.name.removeprefix("athena_ros: /")
            self.health[name] = status.message
            if name == "sim_robot" and not status.message.startswith("rejected"):
                self.sim_values = {kv.key: kv.value for kv in status.values}

    def wait(self, condition, what: str, timeout: float = 600.0, report_s: float = 30.0) -> None:
        """Spin until ``condition``; every ``report_s`` say what the nodes are doing."""
        start = time.monotonic()
        deadline, next_report = start + timeout, start + report_s
        while not condition():
            now = time.monotonic()
            if now > next_report:
                busy = {n: m for n, m in self.health.items() if m not in ("ok", "idle")}
                self.say(f"[loop] waiting for {what} ({now - start:.0f} s): "
                         + ("; ".join(f"{n}: {m}" for n, m in sorted(busy.items())) or "..."))
                next_report = now + report_s
            if now > deadline:
                raise TimeoutError(f"timed out waiting for {what}; logs in {self.cfg.log_dir}")
            self._step(0.05)

    def _step(self, seconds: float) -> None:
        """Spin the client node once, failing at once if a node process has exited."""
        for name, proc in self.procs.items():
            if proc.poll() is not None:
                raise RuntimeError(f"{name} exited ({proc.returncode}); see "
                                   f"{self.cfg.log_dir / (name + '.log')}")
        self.executor.spin_once(timeout_sec=seconds)

    def call(self, srv_type, name: str, request, timeout: float = 20.0, wait: float = 60.0):
        """The answer of service ``name``: :func:`call_service` (deadline ``timeout`` per
        attempt, retried, idempotent requests) after waiting ``wait`` s for it to appear."""
        client = self.node.create_client(srv_type, name)
        try:
            return call_service(client, request, timeout_s=timeout, wait_s=wait,
                                spin=self._step, logger=self.node.get_logger())
        finally:
            self.node.destroy_client(client)

    def labeled(self) -> list[EpisodeEvent]:
        return [e for e in self.state["events"] if e.event == EpisodeEvent.EVENT_LABELED]

    # ---- the round -------------------------------------------------------------------
    def record_demos(self) -> list[str]:
        """Scripted teleop through /action, recorded by the recorder; the defect mix
        (``mix``) decides each demo's quality."""
        from athena_ros.sim.dataset import load_task_mix, plan_dataset

        plan = plan_dataset(self.cfg.tasks, self.cfg.demos_per_task,
                            load_task_mix(self.cfg.mix), self.cfg.seed)
        # The sim's publishers matched by the recorder before the first teleop (/action by the
        # sim itself too), as sim_robot reports: else the first messages reach nobody.
        wanted = {"/action": 2, "/follower_left/joint_states": 1,
                  "/follower_right/joint_states": 1}
        self.wait(lambda: all(int(self.sim_values.get(f"subscribers {t}", 0)) >= k
                              for t, k in wanted.items()),
                  "the recorder matching the sim's topics", 120)
        ids = []
        for k, (task, seed, defect) in enumerate(plan, 1):
            started = self.call(StartEpisode, "/recorder/start_episode",
                                StartEpisode.Request(task=task, kind="demo"))
            if not started.success:
                raise RuntimeError(started.message)
            self.state["status"] = None  # a status of an earlier demo must not end this one
            reset = self.call(ResetSim, "/sim_robot/reset",
                              ResetSim.Request(task=task, seed=seed, teleop=True, defect=defect))
            if not reset.success:
                raise RuntimeError(reset.message)
            self.wait(lambda t=task, s=seed, n=reset.steps: self._teleop_done(t, s, n),
                      "teleop demo")
            stopped = self.call(StopEpisode, "/recorder/stop_episode",
                                StopEpisode.Request(episode_id=started.episode_id), timeout=40.0)
            if not stopped.success:
                raise RuntimeError(stopped.message)
            ids.append(started.episode_id)
            self.defects[started.episode_id] = defect
            self.say(f"[loop] demo {k}/{len(plan)}: {task} ({defect}), {stopped.length} steps")
        return ids

    def _teleop_done(self, task: str, seed: int, steps: int) -> bool:
        s = self.state["status"]
        return (s is not None and (s.task, s.seed, s.step) == (task, seed, steps)
                and not s.teleop_active)

    def train_initial(self) -> Path:
        """The initial policy, on every demo (:func:`~athena_ros.nodes.loop_training.
        train_initial`: our trainer from the request's start, or the plug-in's own)."""
        self.checkpoint, self.start_point = loop_training.train_initial(
            self.cfg, self.checkpoint, self.say)
        return self.checkpoint

    def finetuner_parameters(self) -> dict:
        """The finetuner's parameters (:func:`~athena_ros.nodes.loop_training.
        finetuner_parameters`)."""
        return loop_training.finetuner_parameters(self.cfg, self.checkpoint, self.start_point)

    def start_curation_nodes(self) -> None:
        common = {"bag_root": str(self.cfg.bag_root)}
        plugin, trainer = ({k: v} if v else {} for k, v in (("adapter", self.cfg.adapter),
                                                               ("trainer", self.cfg.trainer)))
        self.start("curator", dataset=self.cfg.dataset, checkpoint=str(self.checkpoint),
                   method=self.cfg.method, ratio=self.cfg.rho(), curate_on_start=False,
                   **common, **plugin)
        self.start("finetuner", **{**self.finetuner_parameters(), **trainer})
        self.start("policy_runner", checkpoint=str(self.checkpoint), tasks=list(self.cfg.tasks),
                   rollouts_per_task=self.cfg.rollouts_per_task, seed=500 + 100 * self.cfg.seed,
                   clock=self.cfg.clock, **plugin)

    def run_rollouts(self) -> dict[str, list[bool]]:
        """One round of policy_runner rollouts; returns each task's outcomes in order (rollout
        k of a task starts from policy_runner's seed + k in every round: paired rounds)."""
        before = len(self.labeled())
        answer = self.call(Trigger, "/policy_runner/run_rollouts", Trigger.Request())
        if not answer.success:
            raise RuntimeError(answer.message)
        n = len(self.cfg.tasks) * self.cfg.rollouts_per_task
        self.wait(lambda: len(self.labeled()) >= before + n, f"{n} labeled rollouts", 1800)
        from athena_ros.episodes.reader import read_episode

        outcomes: dict[str, list[bool]] = {}
        for event in self.labeled()[before:before + n]:
            episode = read_episode(event.path)
            outcomes.setdefault(episode.task, []).append(bool(episode.success))
        return dict(sorted(outcomes.items()))

    def curate_and_finetune(self) -> tuple[CurationResult, PolicyUpdate]:
        answer = self.call(Curate, "/curator/curate", Curate.Request(
            dataset=self.cfg.dataset, method=self.cfg.method, ratio=self.cfg.rho()))
        if not answer.success:
            raise RuntimeError(answer.message)
        self.say(f"[loop] {answer.message}")
        self.wait(lambda: bool(self.state["results"]), "CurationResult", 1800)
        self.say("[loop] curation published; fine-tuning on the retained demos")
        self.wait(lambda: bool(self.state["updates"]), "PolicyUpdate", 1800)
        return self.state["results"][-1], self.state["updates"][-1]


def run_loop(cfg: LoopConfig) -> dict:
    """The whole round; returns the summary (also printed)."""
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.setdefault("MUJOCO_GL", "egl")  # sim_robot renders its cameras headless
    os.environ.setdefault("ROS_LOG_DIR", str(Path("build/ros_log").resolve()))
    seconds: dict[str, float] = {}

    def phase(name: str, work: Callable[[], Any]) -> Any:
        # Each phase's wall time goes in the summary: where a round's minutes go.
        t0 = time.monotonic()
        out = work()
        seconds[name] = round(time.monotonic() - t0, 1)
        print(f"[loop] {name}: {seconds[name]:.0f} s", flush=True)
        return out

    start = time.monotonic()
    with stop_signals_interrupt(), CurationLoop(cfg) as loop:
        phase("record_demos", loop.record_demos)
        phase("train_initial", loop.train_initial)
        phase("start_curation_nodes", loop.start_curation_nodes)
        before = phase("rollouts_before", loop.run_rollouts)
        result, update = phase("curate_and_finetune", loop.curate_and_finetune)
        after = phase("rollouts_after", loop.run_rollouts)
    seconds["total"] = round(time.monotonic() - start, 1)
    out = summary(cfg, loop.defects, loop.checkpoint, result, update, before, after)
    out["seconds"] = seconds
    print(json.dumps(out, indent=2))
    return out
