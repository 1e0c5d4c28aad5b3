"""Closed-loop execution: sample a chunk, execute its first ``execute`` actions, re-plan.

Our flow-matching policy runs through :class:`ChunkExecutor`; a user's policy through its
influence adapter's ``act(observation) -> action chunk`` (:class:`AdapterExecutor`, the
contract in :mod:`athena_ros.influence.adapter`), so that its own rollouts are recorded and
labeled like ours.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from athena_ros.policy.model import FlowMatchingPolicy

if TYPE_CHECKING:
    from athena_ros.episodes.observation import ObservationSpec


def camera_images(policy: FlowMatchingPolicy, sim) -> np.ndarray | None:
    """(n_cam, 3, H, W) uint8 frames of the simulator's cameras the policy observes, resized
    as in training; None for a policy without cameras."""
    from athena_ros.episodes.observation import resize

    spec = policy.config.observation
    if not spec.cameras:
        return None
    return np.stack([resize(sim.render(c), spec.image_size) for c in spec.cameras]
                    ).transpose(0, 3, 1, 2)


def state_input(policy: FlowMatchingPolicy, obs) -> np.ndarray:
    """The policy's state vector of a simulator observation (its spec's layout)."""
    from athena_ros.episodes.observation import state_vector

    return state_vector(obs.qpos, obs.qvel, obs.object_pose, policy.config.observation, "sim")


class ChunkExecutor:
    """Receding-horizon control for one task: ``act(obs)`` returns the next 14-D action.

    A new chunk is sampled from the current observation every ``execute`` steps (default the
    policy's ``config.execute``); noise comes from a generator seeded by ``seed``.
    """

    def __init__(
        self, policy: FlowMatchingPolicy, task: str, seed: int = 0, execute: int | None = None
    ) -> None:
        self.policy = policy.eval()
        self.task = policy.task_onehot([task])
        self.execute = execute or policy.config.execute
        if not 1 <= self.execute <= policy.config.horizon:
            raise ValueError(f"execute must be in [1, {policy.config.horizon}]")
        self.generator = torch.Generator().manual_seed(seed)
        self._chunk: np.ndarray | None = None
        self._k = 0

    @property
    def replans(self) -> bool:
        """True when the next ``act`` samples a new chunk (and needs the camera images)."""
        return self._chunk is None or self._k >= self.execute

    def sample(self, obs: np.ndarray, images: np.ndarray | None = None) -> np.ndarray:
        """A new (horizon, 14) chunk for state ``obs`` (D,) and, for a policy with cameras,
        ``images`` (n_cam, 3, H, W) uint8, its noise drawn from the executor's generator.

        :meth:`act` re-plans through it; a caller that schedules chunks itself (a realtime
        loop sampling the next chunk on another thread) calls it directly, so both draw the
        same noise sequence. Inference mode is entered here because it is per thread.
        """
        s = torch.as_tensor(np.asarray(obs, dtype=np.float32)[None])
        pixels = None if images is None else torch.as_tensor(images)[None]
        with torch.inference_mode():
            chunk = self.policy.sample(s, self.task, self.generator, images=pixels)[0]
        return chunk.numpy().astype(np.float64)

    def act(self, obs: np.ndarray, images: np.ndarray | None = None) -> np.ndarray:
        """The next action for state ``obs`` (D,) and, for a policy with cameras, ``images``
        (n_cam, 3, H, W) uint8 (read only when it :attr:`replans`)."""
        if self.replans:
            self._chunk = self.sample(obs, images)
            self._k = 0
        action = self._chunk[self._k].copy()
        self._k += 1
        return action


def adapter_spec(adapter: Any) -> ObservationSpec:
    """What an adapter's ``act`` observes: the joints and their velocities, the cameras it
    names (``adapter.cameras``, at ``adapter.image_size``, default 24 x 32), and the object pose
    only when it asks (``adapter.object_pose``; the simulator's, a robot may have none)."""
    from athena_ros.episodes.observation import ObservationSpec

    return ObservationSpec(qvel=True, object_pose=bool(getattr(adapter, "object_pose", False)),
                           cameras=tuple(getattr(adapter, "cameras", ()) or ()),
                           image_size=tuple(getattr(adapter, "image_size", (24, 32))))


class AdapterExecutor:
    """Receding-horizon control with a plug-in's ``act``: the interface of
    :class:`ChunkExecutor` (``replans``, ``sample``, ``act``, ``execute``).

    ``act`` gets ``{"qpos": (14,), "qvel": (14,), "task": str}``, ``"object_pose": (7,)`` when
    it asks, and with cameras ``"images": {camera: (H, W, 3) uint8}``; it returns an
    ``(H, 14)`` chunk of joint targets, of which the first ``execute`` rows run (default
    ``adapter.execute``, else the whole chunk)."""

    def __init__(self, adapter: Any, task: str, seed: int = 0, execute: int | None = None
                 ) -> None:
        del seed  # the adapter draws its own noise, if any
        self.adapter, self.task = adapter, task
        self.spec = adapter_spec(adapter)
        self._execute = execute or getattr(adapter, "execute", None)
        self._chunk: np.ndarray | None = None
        self._k = 0

    @property
    def execute(self) -> int:
        """Rows executed per chunk (the chunk's length when neither caller nor adapter says)."""
        if self._execute:
            return int(self._execute)
        return len(self._chunk) if self._chunk is not None else 1

    @property
    def replans(self) -> bool:
        return self._chunk is None or self._k >= min(self.execute, len(self._chunk))

    def sample(self, obs: np.ndarray, images: np.ndarray | None = None) -> np.ndarray:
        """The adapter's chunk for state ``obs`` (qpos, qvel: 28,) and ``images`` (n_cam, 3,
        H, W) uint8 or None; ValueError when it is not a finite (H, 14) array."""
        observation: dict[str, Any] = {"qpos": np.asarray(obs[:14], dtype=np.float64),
                                       "qvel": np.asarray(obs[14:28], dtype=np.float64),
                                       "task": self.task}
        if self.spec.object_pose:
            observation["object_pose"] = np.asarray(obs[28:35], dtype=np.float64)
        if images is not None:
            observation["images"] = {c: np.ascontiguousarray(images[i].transpose(1, 2, 0))
                                     for i, c in enumerate(self.spec.cameras)}
        with torch.inference_mode():
            chunk = self.adapter.act(observation)
        if isinstance(chunk, torch.Tensor):
            chunk = chunk.detach().cpu().numpy()
        chunk = np.asarray(chunk, dtype=np.float64)
        if chunk.ndim == 1:
            chunk = chunk[None]
        if chunk.ndim != 2 or chunk.shape[1] != 14 or not len(chunk) \
                or not np.isfinite(chunk).all():
            raise ValueError(f"adapter act returned {chunk.shape} (finite (H, 14) expected)")
        return chunk

    def act(self, obs: np.ndarray, images: np.ndarray | None = None) -> np.ndarray:
        if self.replans:
            self._chunk = self.sample(obs, images)
            self._k = 0
        action = self._chunk[self._k].copy()
        self._k += 1
        return action


def run_adapter_rollout(adapter: Any, sim, task: str, seed: int, execute: int | None = None,
                        steps: int | None = None) -> Rollout:
    """:func:`run_rollout` with a plug-in's ``act`` (:class:`AdapterExecutor`)."""
    from athena_ros.episodes.observation import resize, state_vector
    from athena_ros.sim import TASKS

    executor = AdapterExecutor(adapter, task, seed=seed, execute=execute)
    spec = executor.spec
    obs = sim.reset(task, seed)
    observations, actions = [obs], []
    for _ in range(steps or TASKS[task].max_steps):
        images = None
        if spec.cameras and executor.replans:
            images = np.stack([resize(sim.render(c), spec.image_size) for c in spec.cameras]
                              ).transpose(0, 3, 1, 2)
        state = state_vector(obs.qpos, obs.qvel, obs.object_pose, spec, "sim")
        action = executor.act(state, images)
        obs = sim.step(action)
        observations.append(obs)
        actions.append(action)
    return Rollout(task, seed, observations, np.array(actions), sim.success(), sim.ever_succeeded)


@dataclass(frozen=True)
class Rollout:
    """One closed-loop episode in the simulator."""

    task: str
    seed: int
    observations: list  # list[athena_ros.sim.Observation], T + 1 entries
    actions: np.ndarray  # (T, 14)
    success: bool  # the task predicate after the last step (the simulator's definition)
    ever_succeeded: bool


def run_rollout(
    policy: FlowMatchingPolicy, sim, task: str, seed: int, execute: int | None = None,
    steps: int | None = None,
) -> Rollout:
    """Run ``policy`` on ``task`` from ``sim.reset(task, seed)`` for ``steps`` (default the
    task's ``max_steps``)."""
    from athena_ros.sim import TASKS

    executor = ChunkExecutor(policy, task, seed=seed, execute=execute)
    obs = sim.reset(task, seed)
    observations, actions = [obs], []
    with torch.inference_mode():
        for _ in range(steps or TASKS[task].max_steps):
            images = camera_images(policy, sim) if executor.replans else None
            action = executor.act(state_input(policy, obs), images)
            obs = sim.step(action)
            observations.append(obs)
            actions.append(action)
    return Rollout(task, seed, observations, np.array(actions), sim.success(), sim.ever_succeeded)


def run_rollouts_batched(
    policy: FlowMatchingPolicy, sims: list, task: str, seeds: list[int],
    execute: int | None = None, steps: int | None = None,
) -> list[tuple[bool, bool]]:
    """``run_rollout`` for several seeds at once, one simulator each, chunks sampled in one
    batch: ``(success, ever_succeeded)`` per seed.

    Every episode re-plans at the same steps and draws its noise from its own generator
    seeded like :class:`ChunkExecutor`'s, so each episode sees the noise of its sequential
    run; only the batched matrix products' rounding differs.
    """
    from athena_ros.sim import TASKS

    if len(sims) < len(seeds):
        raise ValueError(f"{len(seeds)} seeds need as many simulators, got {len(sims)}")
    policy = policy.eval()
    c = policy.config
    execute = execute or c.execute
    if not 1 <= execute <= c.horizon:
        raise ValueError(f"execute must be in [1, {c.horizon}]")
    sims = sims[: len(seeds)]
    generators = [torch.Generator().manual_seed(s) for s in seeds]
    onehot = policy.task_onehot([task] * len(seeds))
    obs = np.stack([state_input(policy, sim.reset(task, s))
                    for sim, s in zip(sims, seeds, strict=True)])
    chunks = None
    with torch.inference_mode():
        for t in range(steps or TASKS[task].max_steps):
            if t % execute == 0:
                noise = torch.cat([
                    torch.randn((1, c.horizon, c.action_dim), generator=g) for g in generators
                ])
                states = torch.as_tensor(obs.astype(np.float32))
                images = (torch.as_tensor(np.stack([camera_images(policy, sim) for sim in sims]))
                          if c.observation.cameras else None)
                chunks = policy.sample(states, onehot, noise=noise, images=images).numpy()
            for i, sim in enumerate(sims):
                step = sim.step(chunks[i, t % execute].astype(np.float64))
                obs[i] = state_input(policy, step)
    return [(bool(sim.success()), bool(sim.ever_succeeded)) for sim in sims]
