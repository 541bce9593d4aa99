"""The paper's exploration (HER reference code): the actor's action plus N(0, noise_eps), clipped to the
action box, replaced by a uniform random action with probability random_eps.

TorchRL's ``AdditiveGaussianModule`` followed by ``EGreedyModule`` computes the same, but their spec checks
cost ~0.5 ms per step here, more than the physics; this module does it in a few tensor operations, inside
the one module the collector calls.
"""

from __future__ import annotations

import torch
from torch import nn


def explore(action: torch.Tensor, noise_eps: float, random_eps: float) -> torch.Tensor:
    """Actions in [-1, 1] perturbed as the paper's exploration does."""
    noisy = (action + noise_eps * torch.randn_like(action)).clamp(-1.0, 1.0)
    random = torch.rand_like(action) * 2.0 - 1.0
    chosen = torch.rand(action.shape[:-1] + (1,)) < random_eps
    return torch.where(chosen, random, noisy)


class ExploringPolicy(nn.Module):
    """(observation, goal) -> exploratory action: a deterministic policy followed by ``explore``."""

    def __init__(self, policy: nn.Module, noise_eps: float, random_eps: float):
        super().__init__()
        self.policy, self.noise_eps, self.random_eps = policy, noise_eps, random_eps

    def forward(self, observation: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        return explore(self.policy(observation, goal), self.noise_eps, self.random_eps)
