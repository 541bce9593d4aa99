"""Running mean/std normalisation of observations and goals, as in the HER reference code."""

from __future__ import annotations

import torch
from torch import nn


class Normalizer(nn.Module):
    """(x - mean) / std, clipped to +-clip; statistics accumulate over everything seen by ``update``.

    The statistics are buffers, so they travel with the policy artefact and its checkpoints.
    """

    def __init__(self, size: int, clip: float = 5.0, eps: float = 0.01):
        super().__init__()
        self.clip, self.eps = clip, eps
        self.register_buffer("total", torch.zeros(size, dtype=torch.float64))
        self.register_buffer("total_squares", torch.zeros(size, dtype=torch.float64))
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))
        self.register_buffer("mean", torch.zeros(size))
        self.register_buffer("std", torch.ones(size))

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        x = x.reshape(-1, self.total.shape[0]).double()
        self.total += x.sum(0)
        self.total_squares += x.square().sum(0)
        self.count += x.shape[0]
        mean = self.total / self.count
        variance = (self.total_squares / self.count - mean.square()).clamp_min(self.eps**2)
        self.mean.copy_(mean)
        self.std.copy_(variance.sqrt())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return ((x - self.mean) / self.std).clamp(-self.clip, self.clip)
