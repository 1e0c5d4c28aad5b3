"""Policy and training configurations: dataclasses whose fields document themselves."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import Any

from athena_ros.episodes.observation import ObservationSpec


@dataclass(frozen=True)
class PolicyConfig:
    """Shape of the action expert; stored as JSON beside the weights."""

    tasks: tuple[str, ...] = ()  # task vocabulary, the one-hot order of the task embedding
    # what the policy observes (state vector and cameras); carried by the checkpoint
    observation: ObservationSpec = field(default_factory=ObservationSpec)
    obs_dim: int = 0  # state vector length; 0: the observation spec's (35 for its default)
    action_dim: int = 14  # ALOHA joint-position targets
    horizon: int = 20  # H: action chunk length predicted per sample
    # actions executed from each sampled chunk before re-planning; the whole chunk by
    # default: on dev seed 100 a defect-mix policy re-planning every 10 steps succeeded in
    # 22% of its rollouts, every 20 in 33% (fewer draws of a defective mode, RESULTS.md)
    execute: int = 20
    hidden: int = 384  # width of the residual MLP
    blocks: int = 3  # residual FiLM blocks
    task_dim: int = 32  # task embedding width (a Linear over the one-hot)
    time_dim: int = 64  # sinusoidal features of tau
    sample_steps: int = 10  # Euler steps from tau = 1 (noise) to tau = 0 (action)
    std_floor: float = 1e-2  # lower bound of normalization std (near-constant dims)
    relative_actions: bool = True  # model chunks as a_{t+k} - qpos_t (joint-space deltas)
    # image encoder, by name in athena_ros.policy.encoder.ENCODERS ("conv": trained from scratch)
    image_encoder: str = "conv"
    image_features: int = 64  # encoder output width per camera

    def __post_init__(self) -> None:
        if isinstance(self.observation, dict):
            object.__setattr__(self, "observation", ObservationSpec.from_dict(self.observation))
        if self.obs_dim == 0:
            object.__setattr__(self, "obs_dim", self.observation.state_dim)
        if self.obs_dim != self.observation.state_dim:
            raise ValueError(f"obs_dim {self.obs_dim} does not match the observation spec "
                             f"({self.observation.describe()})")
        if not 1 <= self.execute <= self.horizon:
            raise ValueError(f"execute must be in [1, horizon={self.horizon}], got {self.execute}")
        if self.sample_steps < 1 or self.blocks < 1 or self.hidden < 1:
            raise ValueError("sample_steps, blocks and hidden must be positive")

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "tasks": list(self.tasks),
                "observation": self.observation.to_dict()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PolicyConfig:
        known = {f.name for f in fields(cls)}
        if unknown := set(data) - known:
            raise ValueError(f"unknown policy config keys {sorted(unknown)}")
        return cls(**{**data, "tasks": tuple(data.get("tasks", ()))})


#: Sizes: ``small`` trains on a 2-core CPU in minutes; ``large`` (>20M parameters) is for
#: benchmarking the influence engine.
PRESETS: dict[str, dict[str, int]] = {
    "tiny": {"hidden": 32, "blocks": 1, "task_dim": 4, "time_dim": 8},
    "small": {"hidden": 384, "blocks": 3},
    "large": {"hidden": 1024, "blocks": 6, "task_dim": 64, "time_dim": 128},
}


@dataclass(frozen=True)
class TrainConfig:
    """Optimization settings (Adam, linear warm-up then cosine decay)."""

    steps: int = 8000
    batch_size: int = 256
    lr: float = 1e-3
    min_lr_ratio: float = 0.05  # final lr = lr * min_lr_ratio
    warmup_steps: int = 200
    weight_decay: float = 0.0
    grad_clip: float = 10.0  # clip of the global gradient norm
    # std (rad) of Gaussian noise added to the arm joint positions of each training
    # observation, the chunk label staying the same absolute targets: the policy learns to
    # steer back to the demonstrated path from states near it (DART-like, without new data)
    state_noise: float = 0.02
    # decay of an exponential moving average of the weights; the checkpoint's weights (used
    # for rollouts and influence) are the average, 0 disables it (standard for flow policies)
    ema: float = 0.0
    seed: int = 0
    checkpoint_every: int = 1000  # also written at the end
    # K > 1: the last K checkpoints (each checkpoint_every steps) are also kept under
    # <out>/history/step_NNNNNN, the members of a checkpoint ensemble (policy.history)
    keep_checkpoints: int = 1
    threads: int = 1  # torch intra-op threads (1: the machine's other work keeps a core)
    # fnmatch patterns over parameter names (model.named_parameters()) that training updates,
    # the rest frozen; () trains them all. ("blocks.2.*", "out.*"): a last-layers head on a
    # base, a cheap ensemble member (policy.ensemble)
    trainable: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "trainable", tuple(self.trainable))

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "trainable": list(self.trainable)}
