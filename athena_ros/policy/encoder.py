"""Image encoders of the policy, by name: ``conv`` (trained from scratch) or one registered.

An encoder maps a batch of camera images ``(N, n_cam, 3, H, W)`` (float, 0 .. 1) to features
``(N, out_features)``; the flow-matching head reads them beside the state. No pretrained
weights are fetched. A user's own encoder plugs in with :func:`register_encoder` before the
policy is built or loaded (the checkpoint stores the encoder's name only, never code).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import torch
from torch import nn
from torch.nn import functional as F

if TYPE_CHECKING:
    from athena_ros.policy.config import PolicyConfig


def spatial_softmax(maps: torch.Tensor) -> torch.Tensor:
    """(N, C, H, W) -> (N, 2C): expected (x, y) in [-1, 1] of each channel's softmax."""
    n, c, h, w = maps.shape
    probs = F.softmax(maps.reshape(n, c, h * w), dim=-1).reshape(n, c, h, w)
    ys = torch.linspace(-1.0, 1.0, h, dtype=maps.dtype, device=maps.device)
    xs = torch.linspace(-1.0, 1.0, w, dtype=maps.dtype, device=maps.device)
    return torch.cat([(probs.sum(2) * xs).sum(-1), (probs.sum(3) * ys).sum(-1)], dim=1)


class ConvEncoder(nn.Module):
    """Per camera (shared weights): three 3x3 convolutions (SiLU, the second strided), spatial
    softmax keypoints, a Linear to ``image_features``; camera features are concatenated.

    All parameters sit in ``nn.Conv2d`` / ``nn.Linear`` layers, which the influence
    featurizer projects (Kronecker features of convolutions, ``influence.featurize``).
    """

    def __init__(self, cameras: int, features: int, channels: int = 32) -> None:
        super().__init__()
        self.cameras = cameras
        self.conv1 = nn.Conv2d(3, channels // 2, 3, padding=1)
        self.conv2 = nn.Conv2d(channels // 2, channels, 3, stride=2, padding=1)
        self.conv3 = nn.Conv2d(channels, channels, 3, padding=1)
        self.proj = nn.Linear(2 * channels, features)
        self.out_features = cameras * features

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        n = images.shape[0]
        x = (images.reshape(n * self.cameras, *images.shape[2:]) - 0.5) * 2.0
        x = F.silu(self.conv3(F.silu(self.conv2(F.silu(self.conv1(x))))))
        return self.proj(spatial_softmax(x)).reshape(n, self.out_features)


EncoderFactory = Callable[["PolicyConfig"], nn.Module]

#: name -> factory(config) returning a module with ``out_features``.
ENCODERS: dict[str, EncoderFactory] = {
    "conv": lambda c: ConvEncoder(len(c.observation.cameras), c.image_features),
}


def register_encoder(name: str, factory: EncoderFactory) -> None:
    """Make ``PolicyConfig(image_encoder=name)`` build ``factory(config)``."""
    ENCODERS[name] = factory


def build_encoder(config: PolicyConfig) -> nn.Module:
    """The encoder the config names; a clear error for an unregistered name."""
    try:
        factory = ENCODERS[config.image_encoder]
    except KeyError:
        raise ValueError(
            f"image encoder {config.image_encoder!r} is not registered (known: "
            f"{sorted(ENCODERS)}); call athena_ros.policy.encoder.register_encoder first"
        ) from None
    encoder = factory(config)
    if not isinstance(getattr(encoder, "out_features", None), int):
        raise ValueError(f"image encoder {config.image_encoder!r} has no int out_features")
    return encoder
