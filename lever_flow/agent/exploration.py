"""The paper's exploration (HER reference code): the actor's action plus N(0, noise_eps), clipped to the
action box, replaced by a uniform random action with probability random_eps.

TorchRL's ``AdditiveGaussianModule`` followed by ``EGreedyModule`` computes the same, but their spec checks
cost ~0.5 ms per step here, more than the physics; this module does it in a few tensor operations.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase


class HERExploration(TensorDictModuleBase):
    """Perturbs ``action`` in place; actions live in [-1, 1]."""

    def __init__(self, noise_eps: float, random_eps: float, action_key: str = "action"):
        super().__init__()
        self.noise_eps, self.random_eps = noise_eps, random_eps
        self.in_keys = self.out_keys = [action_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(self.in_keys[0])
        noisy = (action + self.noise_eps * torch.randn_like(action)).clamp(-1.0, 1.0)
        random = torch.rand_like(action) * 2.0 - 1.0
        chosen = torch.rand(action.shape[:-1] + (1,)) < self.random_eps
        tensordict.set(self.out_keys[0], torch.where(chosen, random, noisy))
        return tensordict
