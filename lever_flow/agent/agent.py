"""The DDPG + HER agent: networks, normalisers, loss, optimisers, replays and counters, and one gradient step
on a batch drawn from its replays. It reads and writes no files: ``checkpoint.py`` saves and loads it."""

from __future__ import annotations

import copy
import math
import random
from collections.abc import Callable

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.objectives import SoftUpdate

from lever_flow.agent import history
from lever_flow.agent.config import AgentConfig
from lever_flow.agent.her import HindsightReplayBuffer, relabel
from lever_flow.agent.loss import DEMONSTRATION, HERDDPGLoss, HERTD3Loss
from lever_flow.agent.networks import Actor, Critic, GoalPolicy, StatePolicy
from lever_flow.agent.normalizer import Normalizer

RewardFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def on_tensors(compute_reward: Callable[[np.ndarray, np.ndarray], np.ndarray]) -> RewardFn:
    """A vectorised reward of (achieved, desired goal) arrays, on tensors, shaped [..., 1] for TorchRL."""

    def reward(achieved: torch.Tensor, desired: torch.Tensor) -> torch.Tensor:
        values = compute_reward(achieved.numpy(), desired.numpy())
        return torch.as_tensor(values, dtype=torch.float32).unsqueeze(-1)

    return reward


def reward_fn_of(env: gym.Env) -> RewardFn:
    """The goal env's own vectorised ``compute_reward``, on tensors."""
    return on_tensors(lambda achieved, desired: env.unwrapped.compute_reward(achieved, desired, None))


def adam(parameters, lr: float) -> torch.optim.Adam:
    """The optimiser of actor and critic: Adam, fused (one kernel for all parameters; on the CPU PyTorch
    otherwise loops over them one by one)."""
    return torch.optim.Adam(parameters, lr, fused=True)


class Agent:
    """Networks, normalisers, loss, optimisers, replay and counters: everything training needs to resume."""

    def __init__(
        self,
        config: AgentConfig,
        observation_size: int,
        goal_size: int,
        action_size: int,
        horizon: int,
        reward_range: tuple[float, float],
        reward_fn: RewardFn,
        *,
        upstream_episodes: TensorDictBase | None = None,
        demonstrations: TensorDictBase | None = None,
    ):
        """An agent with fresh networks, optimisers and counters and an empty replay of its own, for a goal
        env whose ``compute_reward`` is ``reward_fn`` (on tensors) and gives rewards within
        ``reward_range``. ``upstream_episodes`` (fine-tuning: the upstream stage's replay, drawn from at
        ``config.upstream_replay_share``) and ``demonstrations`` (drawn from at
        ``config.demonstrations.batch_share``) each go to a replay of their own, sized to them and never
        written to again."""
        self.config, self.horizon, self.reward_range = config, horizon, reward_range
        self.observation_size, self.goal_size, self.action_size = observation_size, goal_size, action_size
        self.reward_fn = reward_fn
        self.observation_normalizer = Normalizer(observation_size, config.norm_clip, config.norm_eps)
        self.goal_normalizer = Normalizer(goal_size, config.norm_clip, config.norm_eps)
        self.actor = Actor(observation_size, goal_size, action_size, config.hidden_sizes)
        self.critic = Critic(observation_size, goal_size, action_size, config.hidden_sizes)
        actor_module = TensorDictModule(
            self.actor, in_keys=["observation", "desired_goal"], out_keys=["action"]
        )
        critic_module = TensorDictModule(
            self.critic, in_keys=["observation", "desired_goal", "action"], out_keys=["state_action_value"]
        )
        if config.algorithm == "td3":
            self.loss = HERTD3Loss(actor_module, critic_module, config, reward_range)
            critic_params = self.loss.qvalue_network_params
        else:
            self.loss = HERDDPGLoss(actor_module, critic_module, config, reward_range)
            critic_params = self.loss.value_network_params
        self.target_updater = SoftUpdate(self.loss, eps=config.polyak)
        self.actor_optimizer = adam(self.loss.actor_network_params.values(True, True), config.lr_actor)
        self.critic_optimizer = adam(critic_params.values(True, True), config.lr_critic)
        self.replay_generator = torch.Generator().manual_seed(config.seed)
        self.replay = self.make_replay(config.buffer_size)
        if demonstrations is not None:
            config.check_demonstration_share(upstream=upstream_episodes is not None)
        self.upstream_replay = self.replay_of(upstream_episodes)
        # not in checkpoints: the demonstrate stage hands them over again on a resume
        self.demonstration_replay = self.replay_of(demonstrations)
        self.epoch = self.env_steps = self.updates = self.episodes = 0

    def make_replay(self, size: int) -> HindsightReplayBuffer:
        """An empty replay of ``size`` transitions that relabels with the env's reward."""
        config = self.config
        return HindsightReplayBuffer(
            size,
            self.horizon,
            self.reward_fn,
            config.relabel_ratio,
            self.replay_generator,
            config.n_step,
            config.gamma,
        )

    def replay_of(self, episodes: TensorDictBase | None) -> HindsightReplayBuffer | None:
        """A replay holding exactly ``episodes`` (whole episodes [n, horizon]), or None without them."""
        if episodes is None:
            return None
        replay = self.make_replay(episodes.numel())
        replay.extend(episodes)
        return replay

    def update_normalizers(self, episodes: TensorDictBase) -> None:
        """Normaliser statistics from whole episodes [n, horizon], every transition relabelled as training
        will see it (drawing on the replay generator)."""
        n, horizon = episodes.shape
        relabelled = relabel(
            episodes,
            torch.arange(n).repeat_interleave(horizon),
            torch.arange(horizon).repeat(n),
            self.reward_fn,
            self.config.relabel_ratio,
            self.replay_generator,
        )
        self.observation_normalizer.update(relabelled.get("observation"))
        self.goal_normalizer.update(relabelled.get("desired_goal"))

    @property
    def policy(self) -> GoalPolicy:
        """Raw (observation, goal) -> action, deterministic; shares its weights with training."""
        return GoalPolicy(self.observation_normalizer, self.goal_normalizer, self.loss.actor_network.module)

    @property
    def history_size(self) -> int:
        """Entries of the observation that are the policy's memory (agent/history.py), not the env's."""
        return self.config.previous_actions * self.action_size

    def state_policy(self) -> StatePolicy:
        """The policy artefact: 20-dim state (and its memory) -> 4-dim action, an independent copy."""
        own = self.observation_size - self.history_size
        return StatePolicy(copy.deepcopy(self.policy), own, self.goal_size, self.history_size).eval()

    def normalize(self, batch: TensorDictBase) -> TensorDictBase:
        for prefix in ((), ("next",)):
            batch.set(
                (*prefix, "observation"), self.observation_normalizer(batch.get((*prefix, "observation")))
            )
            batch.set((*prefix, "desired_goal"), self.goal_normalizer(batch.get((*prefix, "desired_goal"))))
        return batch

    def batch_rows(self, batch_size: int) -> tuple[int, int, int]:
        """Rows of every batch from the agent's own replay, the upstream stage's and the demonstrations."""
        return self.config.batch_rows(
            batch_size,
            upstream=self.upstream_replay is not None,
            demonstrations=self.demonstration_replay is not None,
        )

    def sample(self, batches: int, batch_size: int) -> TensorDictBase:
        """``batches`` normalised batches of relabelled transitions, [batches, batch_size]: each with its
        ``upstream_replay_share`` from the upstream stage's replay when fine-tuning, and its
        ``demonstrations.batch_share`` from the demonstrations (marked ``DEMONSTRATION``) when it has them;
        own rows first, then the upstream's, then the demonstrations'."""
        own, upstream, demonstrated = self.batch_rows(batch_size)
        parts = [self.replay.sample(batches * own).reshape(batches, own)]
        if upstream:
            parts.append(self.upstream_replay.sample(batches * upstream).reshape(batches, upstream))
        if demonstrated:
            shown = self.demonstration_replay.sample(batches * demonstrated).reshape(batches, demonstrated)
            for part in parts:
                part.set(DEMONSTRATION, torch.zeros(part.shape, dtype=torch.bool))
            parts.append(shown.set(DEMONSTRATION, torch.ones(shown.shape, dtype=torch.bool)))
        drawn = torch.cat(parts, dim=1) if len(parts) > 1 else parts[0]
        return self.normalize(drawn)

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        """One gradient step of the critic (and, unless TD3 delays it, the actor) on a normalised batch."""
        self.critic_optimizer.zero_grad()
        self.actor_optimizer.zero_grad()
        update_actor = self.config.algorithm == "ddpg" or self.updates % self.config.td3_actor_delay == 0
        if update_actor:
            losses = self.loss(batch)
            critic_loss, actor_loss = losses[self.loss.value_loss_key], losses["loss_actor"]
            (critic_loss + actor_loss).backward()  # disjoint parameters: one backward serves both
            self.actor_optimizer.step()
        else:
            critic_loss, info = self.loss.value_loss(batch)
            critic_loss.backward()
            losses = {"q_mean": info["pred_value"][0].mean()}
        self.critic_optimizer.step()
        self.updates += 1
        out = {"critic_loss": float(critic_loss.detach()), "q_mean": float(losses["q_mean"])}
        if update_actor:
            out["actor_loss"] = float(actor_loss.detach())
            if "bc_loss" in losses.keys():  # the batch had demonstration rows
                out["bc_loss"] = float(losses["bc_loss"])
                out["bc_filter_rate"] = float(losses["bc_filter_rate"])
        return out

    def load_networks(self, state: dict) -> None:
        """The actor, the critic, their targets and the normalisers from a checkpoint's ``state``."""
        self.loss.load_state_dict(state["loss"])  # actor, critic and their targets
        self.observation_normalizer.load_state_dict(state["observation_normalizer"])
        self.goal_normalizer.load_state_dict(state["goal_normalizer"])


class TrainingDiverged(ValueError):
    """A loss that is no longer a number: the networks hold NaN or infinities."""


def check_finite(losses: dict, agent: Agent) -> None:
    """``TrainingDiverged`` unless every loss of the last update is finite."""
    bad = {name: float(value) for name, value in losses.items() if not math.isfinite(float(value))}
    if bad:
        said = ", ".join(f"{name} {value}" for name, value in bad.items())
        raise TrainingDiverged(
            f"training diverged in epoch {agent.epoch + 1} ({said}): try lower learning rates; no policy "
            "of it is kept"
        )


def seed_everything(seed: int) -> None:
    """Seed torch's, numpy's and Python's random streams: a training run's fresh start."""
    torch.manual_seed(seed)
    np.random.seed(seed)
    random.seed(seed)


def make_agent(env: gym.Env, config: AgentConfig, demonstrations: TensorDictBase | None = None) -> Agent:
    """A fresh agent for ``env``, the task's goal env (the memory ``config.previous_actions`` adds to its
    observation is counted here): every random stream seeded with ``config.seed`` before its networks are
    drawn; with ``demonstrations`` (whole episodes [n, horizon]), its normalisers have seen them as the
    batches will."""
    seed_everything(config.seed)
    agent = Agent(
        config,
        history.observation_size(env, config.previous_actions),
        env.observation_space["desired_goal"].shape[0],
        env.action_space.shape[0],
        env.unwrapped.horizon,
        reward_range_of(env),
        reward_fn_of(env),
        demonstrations=demonstrations,
    )
    if demonstrations is not None:
        agent.update_normalizers(demonstrations)
    return agent


def reward_range_of(env: gym.Env) -> tuple[float, float]:
    """The (lowest, highest) reward a goal env declares it gives (``reward_range``): the value targets'
    bounds come from it."""
    declared = getattr(env.unwrapped, "reward_range", None)
    if declared is None or len(declared) != 2 or not -math.inf < declared[0] <= declared[1] < math.inf:
        raise ValueError(
            f"{type(env.unwrapped).__name__}: reward_range={declared!r}: declare (lowest, highest)"
        )
    return float(declared[0]), float(declared[1])
