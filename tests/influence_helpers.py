"""Regression samples and their squared-loss adapter, shared by the brute-force influence tests
(test_influence_bruteforce: a ridge model; test_influence_finetuned: a network at a fine-tuned
theta*)."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class Point:
    """One regression sample: the engine's sample id, input and target."""

    sample_id: str
    x: torch.Tensor
    y: torch.Tensor


class SquaredLossAdapter:
    """Squared loss of a model's first output; the (tau, eps) draws are unused by it."""

    noise_shape = (1,)

    def __init__(self, model: torch.nn.Module) -> None:
        self.model = model

    def episode_samples(self, episode):
        return episode

    def collate(self, samples):
        return {"x": torch.stack([s.x for s in samples]), "y": torch.stack([s.y for s in samples])}

    def training_loss(self, batch, tau, eps):
        return 0.5 * (self.model(batch["x"])[:, 0] - batch["y"]) ** 2

    test_quantity = training_loss
