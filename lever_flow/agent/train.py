"""DDPG + HER training, top to bottom: epochs of cycles (collect episodes, then gradient updates), then
deterministic test episodes. Library pieces are TorchRL's: ``Collector``, storage, ``DDPGLoss`` (extended in
``loss.py``), ``SoftUpdate`` and the exploration modules; the loop is ours, in the style of CleanRL."""

from __future__ import annotations

import copy
import io
import logging
import math
import os
import pickle
import random
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.collectors import BaseCollector
from torchrl.objectives import SoftUpdate
from tqdm import tqdm

from lever_flow.agent.collectors import build_collector
from lever_flow.agent.config import AgentConfig, CollectorConfig
from lever_flow.agent.exploration import ExploringPolicy
from lever_flow.agent.her import HindsightReplayBuffer, relabel
from lever_flow.agent.loss import DEMONSTRATION, HERDDPGLoss, HERTD3Loss
from lever_flow.agent.networks import Actor, Critic, GoalPolicy, StatePolicy
from lever_flow.agent.normalizer import Normalizer

logging.getLogger("torchrl").setLevel(logging.WARNING)

EnvFactory = Callable[[], gym.Env]
AGENT_SETTINGS = frozenset(f.name for f in fields(AgentConfig))
TEST_SEED_OFFSET = 1_000_000  # test episodes use seeds no training episode uses
HELD_OUT_SEED = 5_000_000  # final held-out evaluations: seeds no training or test episode uses
DEMONSTRATION_SEED = 3_000_000  # the oracle's demonstrations: seeds no training, test or held-out one uses


def held_out_seeds(agent_seed: int, episodes: int) -> list[int]:
    """Seeds of the held-out evaluation episodes of an agent trained with ``agent_seed``."""
    return [HELD_OUT_SEED + agent_seed * 10_000 + i for i in range(episodes)]


def demonstration_seeds(seed: int, episodes: int) -> list[int]:
    """Seeds of the demonstration episodes a demonstrate stage with ``seed`` records."""
    return [DEMONSTRATION_SEED + seed * 10_000 + i for i in range(episodes)]


@dataclass
class EpochMetrics:
    """What one epoch measured; names as they are logged."""

    epoch: int
    success_rate: float  # of the deterministic test episodes
    critic_loss: float
    actor_loss: float
    q_mean: float
    env_steps: int  # training env steps so far
    updates: int  # gradient updates so far
    env_steps_per_s: float  # during this epoch's collection
    updates_per_s: float  # during this epoch's updates
    seconds: float  # wall time of the epoch
    # with demonstrations: the Q-filtered cloning loss, and the share of demonstration rows the filter passed
    bc_loss: float | None = None
    bc_filter_rate: float | None = None


@dataclass
class TrainResult:
    agent: Agent
    history: list[EpochMetrics] = field(default_factory=list)

    @property
    def success_rate(self) -> float:
        return self.history[-1].success_rate if self.history else 0.0


def reward_fn_of(env: gym.Env) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
    """The env's own vectorised ``compute_reward``, on tensors, shaped [..., 1] for TorchRL."""

    def reward(achieved: torch.Tensor, desired: torch.Tensor) -> torch.Tensor:
        values = env.unwrapped.compute_reward(achieved.numpy(), desired.numpy(), None)
        return torch.as_tensor(values, dtype=torch.float32).unsqueeze(-1)

    return reward


def adam(parameters, lr: float) -> torch.optim.Adam:
    """The optimiser of actor and critic: Adam, fused (one kernel for all parameters; on the CPU PyTorch
    otherwise loops over them one by one)."""
    return torch.optim.Adam(parameters, lr, fused=True)


class Agent:
    """Networks, normalisers, loss, optimisers, replay and counters: everything training needs to resume."""

    def __init__(
        self, config: AgentConfig, observation_size: int, goal_size: int, action_size: int, horizon: int
    ):
        self.config, self.horizon = config, horizon
        self.observation_size, self.goal_size, self.action_size = observation_size, goal_size, action_size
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
            self.loss = HERTD3Loss(actor_module, critic_module, config)
            critic_params = self.loss.qvalue_network_params
        else:
            self.loss = HERDDPGLoss(actor_module, critic_module, config)
            critic_params = self.loss.value_network_params
        self.target_updater = SoftUpdate(self.loss, eps=config.polyak)
        self.actor_optimizer = adam(self.loss.actor_network_params.values(True, True), config.lr_actor)
        self.critic_optimizer = adam(critic_params.values(True, True), config.lr_critic)
        self.replay_generator = torch.Generator().manual_seed(config.seed)
        self.replay: HindsightReplayBuffer | None = None  # made by train(), which knows the env's reward
        self.saved_episodes: TensorDictBase | None = None  # a checkpoint's replay, until train() refills
        # fine-tuning: the upstream stage's episodes, drawn from at config.upstream_replay_share; held as
        # loaded until train() puts them in their own replay
        self.upstream_replay: HindsightReplayBuffer | None = None
        self.upstream_episodes: TensorDictBase | None = None
        # learning from demonstrations: the demonstrate stage's episodes, drawn from at
        # config.demonstrations.batch_share; train() puts them in a replay of their own size that nothing
        # else writes to (not in checkpoints: the stage hands them to train() again on a resume)
        self.demonstration_replay: HindsightReplayBuffer | None = None
        self.epoch = self.env_steps = self.updates = self.episodes = 0

    @property
    def policy(self) -> GoalPolicy:
        """Raw (observation, goal) -> action, deterministic; shares its weights with training."""
        return GoalPolicy(self.observation_normalizer, self.goal_normalizer, self.loss.actor_network.module)

    def state_policy(self) -> StatePolicy:
        """The policy artefact: 20-dim state -> 4-dim action, an independent copy."""
        return StatePolicy(copy.deepcopy(self.policy), self.observation_size).eval()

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

    @classmethod
    def fine_tune_from(cls, path: str | Path, config: AgentConfig) -> Agent:
        """A new agent that starts from a checkpoint's networks, targets and normalisers, with fresh
        optimisers at ``config``'s learning rates, an empty replay buffer and its own counters; with
        ``config.upstream_replay_share`` it also draws on the checkpoint's replay."""
        state = read_checkpoint(path)
        agent = cls(config, *state["sizes"])
        agent._load_policy_and_critic(state)
        if config.upstream_replay_share > 0:
            if "replay" not in state:
                raise ValueError(
                    f"{path}: upstream_replay_share={config.upstream_replay_share} needs a checkpoint "
                    "saved with its replay buffer, and this one has none"
                )
            agent.upstream_episodes = episodes_from_plain(state["replay"])
        return agent

    def _load_policy_and_critic(self, state: dict) -> None:
        self.loss.load_state_dict(state["loss"])  # actor, critic and their targets
        self.observation_normalizer.load_state_dict(state["observation_normalizer"])
        self.goal_normalizer.load_state_dict(state["goal_normalizer"])

    # --- checkpoints -------------------------------------------------------------------------------

    def state_dict(self, include_replay: bool = False) -> dict:
        state = {
            "config": asdict(self.config),
            "sizes": (self.observation_size, self.goal_size, self.action_size, self.horizon),
            "loss": self.loss.state_dict(),  # actor, critic and their targets
            "observation_normalizer": self.observation_normalizer.state_dict(),
            "goal_normalizer": self.goal_normalizer.state_dict(),
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "critic_optimizer": self.critic_optimizer.state_dict(),
            "counters": {
                "epoch": self.epoch,
                "env_steps": self.env_steps,
                "updates": self.updates,
                "episodes": self.episodes,
            },
            "rng": {
                "torch": torch.get_rng_state(),
                "replay": self.replay_generator.get_state(),
                "numpy": numpy_rng_to_plain(np.random.get_state()),
                "python": random.getstate(),  # a tuple of ints: plain
            },
        }
        if include_replay and self.replay is not None:
            state["replay"] = self.replay.episodes().to_dict()
        if include_replay and self.upstream_replay is not None:
            state["upstream_replay"] = self.upstream_replay.episodes().to_dict()
        return state

    def load_state_dict(self, state: dict) -> None:
        self._load_policy_and_critic(state)
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.critic_optimizer.load_state_dict(state["critic_optimizer"])
        for name, value in state["counters"].items():
            setattr(self, name, value)
        torch.set_rng_state(state["rng"]["torch"])
        self.replay_generator.set_state(state["rng"]["replay"])
        np.random.set_state(numpy_rng_from_plain(state["rng"]["numpy"]))
        random.setstate(state["rng"]["python"])
        self.saved_episodes = episodes_from_plain(state.get("replay"))
        self.upstream_episodes = episodes_from_plain(state.get("upstream_replay"))

    def save(self, path: str | Path, include_replay: bool = False) -> None:
        """Write the checkpoint whole or not at all: a Ctrl-C while writing leaves the previous one."""
        path = Path(path)
        partial = path.with_name(f".{path.name}.partial")
        # serialised in memory first: torch's own file writer reports a full disk as a cryptic RuntimeError
        serialised = io.BytesIO()
        torch.save(self.state_dict(include_replay), serialised)
        try:
            partial.write_bytes(serialised.getbuffer())
            os.replace(partial, path)
        except OSError as error:
            raise OSError(error.errno, f"cannot write the checkpoint: {error.strerror}", str(path)) from None
        finally:
            partial.unlink(missing_ok=True)

    @classmethod
    def load(cls, path: str | Path, config: AgentConfig | None = None) -> Agent:
        state = read_checkpoint(path)
        # a checkpoint saved before grasp_start_probability moved to the task's config still holds it
        saved = {k: v for k, v in state["config"].items() if k in AGENT_SETTINGS}
        agent = cls(
            config or AgentConfig(**{**saved, "hidden_sizes": tuple(saved["hidden_sizes"])}),
            *state["sizes"],
        )
        agent.load_state_dict(state)
        return agent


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


class CheckpointError(ValueError):
    """A file that is not a lever-flow checkpoint."""


CHECKPOINT_KEYS = ("config", "sizes", "loss", "observation_normalizer", "goal_normalizer")


def read_checkpoint(path: str | Path) -> dict:
    """The state ``Agent.save`` wrote to ``path``; a ``CheckpointError`` naming the file if it is not one."""
    if not Path(path).is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    try:  # tensors and plain values only: a checkpoint from a shared store never runs code
        state = torch.load(path, weights_only=True)
    except pickle.UnpicklingError as error:
        if "Unsupported global" not in str(error):  # not a pickle of objects: not a checkpoint at all
            raise CheckpointError(f"{path}: not a lever-flow checkpoint (UnpicklingError)") from None
        # objects beyond tensors and plain values: planted, or written before checkpoints were plain
        raise CheckpointError(
            f"{path}: holds objects other than tensors and plain values, which are not loaded (a checkpoint "
            "written by lever-flow before 2026-12-17 does too: train it again to re-create it)"
        ) from None
    except Exception as error:  # the unpickler fails on other files with whatever it met first
        raise CheckpointError(f"{path}: not a lever-flow checkpoint ({type(error).__name__})") from None
    missing = [key for key in CHECKPOINT_KEYS if not isinstance(state, dict) or key not in state]
    if missing:
        raise CheckpointError(f"{path}: not a lever-flow checkpoint (it has no {', '.join(missing)})")
    return state


def numpy_rng_to_plain(state: tuple) -> dict:
    """numpy's legacy RNG state (its key array is no plain value) as plain values and a tensor."""
    name, keys, position, has_gauss, cached = state
    return {
        "name": name,
        "keys": torch.from_numpy(keys.astype(np.int64)),
        "position": int(position),
        "has_gauss": int(has_gauss),
        "cached_gaussian": float(cached),
    }


def numpy_rng_from_plain(plain: dict) -> tuple:
    keys = plain["keys"].numpy().astype(np.uint32)
    return plain["name"], keys, plain["position"], plain["has_gauss"], plain["cached_gaussian"]


def episodes_from_plain(plain: dict | None) -> TensorDictBase | None:
    """Episodes [n, horizon] from the nested dict of tensors a checkpoint holds them as."""
    if plain is None:
        return None
    first = plain
    while isinstance(first, dict):
        first = next(iter(first.values()))
    return TensorDict(plain, batch_size=first.shape[:2])


# --- factories ---------------------------------------------------------------------------------------


def make_agent(env: gym.Env, config: AgentConfig) -> Agent:
    spaces = env.observation_space
    return Agent(
        config,
        spaces["observation"].shape[0],
        spaces["desired_goal"].shape[0],
        env.action_space.shape[0],
        env.unwrapped.horizon,
    )


def make_collector(make_env: EnvFactory, agent: Agent, collection: CollectorConfig) -> BaseCollector:
    """TorchRL's collector of a cycle's episodes (one env per episode, stepped together in a
    ``GoalEnvBatch``: the policy and the collector's bookkeeping run once per step for all of them; split
    over worker processes or Ray actors as ``collection`` says), acting with the paper's exploration: the
    actor's action plus N(0, noise_eps), clipped, or with probability random_eps a uniform random action.
    Each row of a batch is one whole episode."""
    exploring = TensorDictModule(
        ExploringPolicy(agent.policy, agent.config.noise_eps, agent.config.random_eps),
        in_keys=["observation", "desired_goal"],
        out_keys=["action"],
    )
    return build_collector(
        make_env,
        exploring,
        agent.config.episodes_per_cycle,
        agent.horizon,
        collection,
        agent.config.torch_threads,
    )


def make_replay(agent: Agent, env: gym.Env, size: int | None = None) -> HindsightReplayBuffer:
    return HindsightReplayBuffer(
        size or agent.config.buffer_size,
        agent.horizon,
        reward_fn_of(env),
        agent.config.relabel_ratio,
        agent.replay_generator,
    )


def as_episodes(batch: TensorDictBase, horizon: int) -> TensorDictBase:
    """A collector batch ([frames] or [envs, frames]) as whole episodes [n, horizon]; checks it is."""
    episodes = batch.reshape(-1, horizon)
    truncated = episodes.get(("next", "done"))[..., 0]
    if not bool(truncated[:, -1].all()) or bool(truncated[:, :-1].any()):
        raise RuntimeError("collector batch is not made of whole episodes")
    return episodes.exclude("collector")


def evaluate(policy: GoalPolicy, envs: Sequence[gym.Env], seeds: list[int]) -> float:
    """Success rate of the deterministic policy over one episode per seed; the envs run side by side,
    one batched policy call per step (the policy's cost per call is most of its cost)."""
    successes = 0
    with torch.no_grad():
        for first in range(0, len(seeds), len(envs)):
            chunk = seeds[first : first + len(envs)]
            running = list(envs[: len(chunk)])
            observations = [env.reset(seed=seed)[0] for env, seed in zip(running, chunk)]
            while running:
                actions = policy(
                    torch.as_tensor(np.stack([o["observation"] for o in observations])),
                    torch.as_tensor(np.stack([o["desired_goal"] for o in observations])),
                ).numpy()
                still_running, observations_left = [], []
                for env, action in zip(running, actions):
                    observation, _, terminated, truncated, info = env.step(action)
                    if terminated or truncated:
                        successes += bool(info["is_success"])
                    else:
                        still_running.append(env)
                        observations_left.append(observation)
                running, observations = still_running, observations_left
    return successes / len(seeds)


def mean_of(losses: list[dict[str, float]], name: str) -> float | None:
    """The mean of ``name`` over the updates that measured it (None if none did)."""
    values = [x[name] for x in losses if name in x]
    return float(np.mean(values)) if values else None


def update_normalizers(agent: Agent, episodes: TensorDictBase, reward_fn) -> None:
    """Normaliser statistics from whole episodes [n, horizon], every transition relabelled as training will
    see it (drawing on the agent's replay generator)."""
    n, horizon = episodes.shape
    relabelled = relabel(
        episodes,
        torch.arange(n).repeat_interleave(horizon),
        torch.arange(horizon).repeat(n),
        reward_fn,
        agent.config.relabel_ratio,
        agent.replay_generator,
    )
    agent.observation_normalizer.update(relabelled.get("observation"))
    agent.goal_normalizer.update(relabelled.get("desired_goal"))


# Settings a run may change between its checkpoints: how long it trains and on how many threads.
RESUMABLE_CHANGES = ("epochs", "torch_threads")


def check_resumable(trained: AgentConfig, config: AgentConfig) -> None:
    """ValueError unless ``config`` trains on what ``trained`` made, changing only ``RESUMABLE_CHANGES``."""
    for name in (f.name for f in fields(trained)):
        now, then = getattr(config, name), getattr(trained, name)
        if name not in RESUMABLE_CHANGES and now != then:
            raise ValueError(
                f"{name}={now!r}: the agent was trained with {name}={then!r}; training "
                f"on may change only {' and '.join(RESUMABLE_CHANGES)} (fine-tuning starts afresh from it)"
            )


# --- the loop ----------------------------------------------------------------------------------------


def train(
    make_env: EnvFactory,
    config: AgentConfig | None = None,
    *,
    agent: Agent | None = None,
    collection: CollectorConfig | None = None,
    on_epoch: Callable[[EpochMetrics, Agent], None] | None = None,
    progress: bool = True,
    demonstrations: TensorDictBase | None = None,
) -> TrainResult:
    """Train until the agent has ``config.epochs`` epochs: from scratch, from a fresh ``agent`` (fine-tuning,
    see ``Agent.fine_tune_from``), or on from a loaded checkpoint (which resumes exactly: its counters seed
    the episodes and its RNG states continue, so the same ``config`` gives the run an interruption broke
    off; a larger ``epochs`` trains it on). ``collection`` says where episodes are collected (default: in
    this process). ``demonstrations``, whole episodes [n, horizon] as the collector's (pass the same ones
    again to resume), go to a replay of their own from which every batch draws
    ``config.demonstrations.batch_share``, and the actor clones them where the critic prefers them."""
    config = config or (agent.config if agent is not None else AgentConfig())
    if agent is not None:
        check_resumable(agent.config, config)
        agent.config = config  # its checkpoints record the run's epochs
        if agent.epoch >= config.epochs:  # trained to its end already
            return TrainResult(agent)
    torch.set_num_threads(config.torch_threads)
    test_envs = [make_env() for _ in range(config.test_episodes)]
    test_env = test_envs[0]  # also tells the agent the env's sizes and reward
    fresh = agent is None or agent.updates == 0
    if fresh:  # a fresh start (or fine-tune) seeds every random stream
        torch.manual_seed(config.seed)
        np.random.seed(config.seed)
        random.seed(config.seed)
    if agent is None:
        agent = make_agent(test_env, config)
    if agent.replay is None:
        agent.replay = make_replay(agent, test_env)
        if agent.saved_episodes is not None:
            agent.replay.extend(agent.saved_episodes)
            agent.saved_episodes = None
    if agent.upstream_episodes is not None and agent.upstream_replay is None:
        agent.upstream_replay = make_replay(agent, test_env, agent.upstream_episodes.numel())
        agent.upstream_replay.extend(agent.upstream_episodes)
        agent.upstream_episodes = None  # the replay holds them now
    if demonstrations is not None and agent.demonstration_replay is None:
        config.check_demonstration_share(upstream=agent.upstream_replay is not None)
        # sized to them exactly and never extended: collected episodes go to agent.replay only
        agent.demonstration_replay = make_replay(agent, test_env, demonstrations.numel())
        agent.demonstration_replay.extend(demonstrations)
        if fresh:  # the normalisers see the demonstrations as the batches will (a checkpoint has them)
            update_normalizers(agent, demonstrations, reward_fn_of(test_env))
    collection = collection or CollectorConfig()
    rng = torch.get_rng_state()  # building the collector draws random numbers: keep the stream exact
    collector = make_collector(make_env, agent, collection)
    if collection.prefetches:  # its worker runs ahead: seeded once, not per cycle
        collector.set_seed(config.seed + agent.episodes)
    batches = iter(collector)
    torch.set_rng_state(rng)
    reward_fn = reward_fn_of(test_env)
    result = TrainResult(agent)
    epochs = config.epochs - agent.epoch
    bar = tqdm(total=epochs * config.cycles_per_epoch, disable=not progress, unit="cycle", leave=False)
    last_success, collect_total, first_step = 0.0, 0.0, agent.env_steps  # for the progress bar

    try:
        for _ in range(epochs):
            epoch_start, collect_time, update_time = time.perf_counter(), 0.0, 0.0
            losses = []
            for _ in range(config.cycles_per_epoch):
                # 1. collect whole episodes with exploration; each cycle is seeded by the episode count (a
                # prefetching collector, whose worker runs a cycle ahead, was seeded once)
                t = time.perf_counter()
                if not collection.prefetches:
                    collector.set_seed(config.seed + agent.episodes)
                episodes = as_episodes(next(batches), agent.horizon)
                agent.replay.extend(episodes)
                agent.episodes += episodes.shape[0]
                agent.env_steps += episodes.numel()
                # 2. normaliser statistics from the new episodes, relabelled as training will see them
                update_normalizers(agent, episodes, reward_fn)
                collect_time += time.perf_counter() - t
                # 3. gradient updates on relabelled batches, then the targets follow; neither replay nor
                # normaliser changes during the updates, so the cycle's batches are drawn and normalised
                # at once
                t = time.perf_counter()
                drawn = agent.sample(config.updates_per_cycle, config.batch_size)
                for batch in drawn.unbind(0):
                    losses.append(agent.update(batch))
                check_finite(losses[-1], agent)  # before a diverged policy collects or is saved
                agent.target_updater.step()
                update_time += time.perf_counter() - t
                bar.update()
                # a prefetching worker collects all epoch long
                collected = time.perf_counter() - epoch_start if collection.prefetches else collect_time
                steps_per_s = (agent.env_steps - first_step) / max(collect_total + collected, 1e-9)
                bar.set_postfix(
                    epoch=agent.epoch + 1, success=f"{last_success:.2f}", steps_per_s=f"{steps_per_s:.0f}"
                )
            if collection.prefetches:
                collect_time = time.perf_counter() - epoch_start
            # 4. deterministic test episodes on held-out seeds
            agent.epoch += 1
            seeds = [
                TEST_SEED_OFFSET + config.seed * 10_000 + agent.epoch * config.test_episodes + i
                for i in range(config.test_episodes)
            ]
            success = evaluate(agent.policy, test_envs, seeds)
            metrics = EpochMetrics(
                epoch=agent.epoch,
                success_rate=success,
                critic_loss=float(np.mean([x["critic_loss"] for x in losses])),
                actor_loss=float(np.mean([x["actor_loss"] for x in losses if "actor_loss" in x])),
                q_mean=float(np.mean([x["q_mean"] for x in losses])),
                env_steps=agent.env_steps,
                updates=agent.updates,
                env_steps_per_s=config.cycles_per_epoch
                * config.episodes_per_cycle
                * agent.horizon
                / max(collect_time, 1e-9),
                updates_per_s=config.cycles_per_epoch * config.updates_per_cycle / max(update_time, 1e-9),
                seconds=time.perf_counter() - epoch_start,
                bc_loss=mean_of(losses, "bc_loss"),
                bc_filter_rate=mean_of(losses, "bc_filter_rate"),
            )
            result.history.append(metrics)
            last_success, collect_total = success, collect_total + collect_time
            if on_epoch is not None:
                on_epoch(metrics, agent)
    finally:  # however it ends (a Ctrl-C, a full disk): the bar clears its line, the workers stop
        bar.close()
        collector.shutdown()
        for env in test_envs:
            env.close()
    return result
