"""Actor, critic and the policy artefact. Networks read the goal as its own input, so relabelled goals
reach them; the actor and critic work on normalised inputs, the policy artefact normalises itself."""

from __future__ import annotations

import torch
from torch import nn

from lever_flow.agent.normalizer import Normalizer


def linear(inputs: int, outputs: int) -> nn.Linear:
    """A dense layer initialised as the HER reference code's: Glorot-uniform weights, zero biases
    (PyTorch's default draws both from a narrower uniform)."""
    layer = nn.Linear(inputs, outputs)
    nn.init.xavier_uniform_(layer.weight)
    nn.init.zeros_(layer.bias)
    return layer


def mlp(inputs: int, outputs: int, hidden: tuple[int, ...]) -> nn.Sequential:
    layers, width = [], inputs
    for size in hidden:
        layers += [linear(width, size), nn.ReLU()]
        width = size
    layers.append(linear(width, outputs))
    return nn.Sequential(*layers)


class Actor(nn.Module):
    """(normalised observation, normalised goal) -> action in [-1, 1]."""

    def __init__(self, observation_size: int, goal_size: int, action_size: int, hidden: tuple[int, ...]):
        super().__init__()
        self.net = mlp(observation_size + goal_size, action_size, hidden)

    def forward(self, observation: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(torch.cat([observation, goal], -1)))


class Critic(nn.Module):
    """(normalised observation, normalised goal, action) -> Q."""

    def __init__(self, observation_size: int, goal_size: int, action_size: int, hidden: tuple[int, ...]):
        super().__init__()
        self.net = mlp(observation_size + goal_size + action_size, 1, hidden)

    def forward(self, observation: torch.Tensor, goal: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([observation, goal, action], -1))


class GoalPolicy(nn.Module):
    """Raw observation and goal -> action: the normalisers and the actor, as used to act."""

    def __init__(self, observation_normalizer: Normalizer, goal_normalizer: Normalizer, actor: Actor):
        super().__init__()
        self.observation_normalizer, self.goal_normalizer, self.actor = (
            observation_normalizer,
            goal_normalizer,
            actor,
        )

    def forward(self, observation: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        return self.actor(self.observation_normalizer(observation), self.goal_normalizer(goal))


class StatePolicy(nn.Module):
    """The policy artefact: the 20-dim state (in docs/spec.md's order: 19 observation entries, then the goal)
    -> the 4-dim action; with ``history_size``, the state followed by that many entries of what the policy
    remembers (agent/history.py), which its actor reads after the observation. Plain ``torch.nn.Module``,
    exportable with ``torch.export``, explainable by SHAP."""

    def __init__(self, policy: GoalPolicy, observation_size: int, goal_size: int = 1, history_size: int = 0):
        super().__init__()
        self.policy, self.observation_size = policy, observation_size
        self.goal_size, self.history_size = goal_size, history_size

    @property
    def input_size(self) -> int:
        return self.observation_size + self.goal_size + self.history_size

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        observation, goal = state[..., : self.observation_size], state[..., self.observation_size :]
        if self.history_size:
            observation = torch.cat([observation, goal[..., self.goal_size :]], -1)
            goal = goal[..., : self.goal_size]
        return self.policy(observation, goal)


def make_state_policy(
    observation_size: int,
    goal_size: int,
    action_size: int,
    hidden: tuple[int, ...],
    norm_clip: float,
    norm_eps: float,
    history_size: int = 0,
) -> StatePolicy:
    """A fresh policy artefact of these sizes and settings (its weights drawn as a new actor's);
    ``observation_size`` counts the ``history_size`` entries the actor reads after the observation."""
    policy = GoalPolicy(
        Normalizer(observation_size, norm_clip, norm_eps),
        Normalizer(goal_size, norm_clip, norm_eps),
        Actor(observation_size, goal_size, action_size, hidden),
    )
    return StatePolicy(policy, observation_size - history_size, goal_size, history_size).eval()
