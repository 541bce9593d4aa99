"""DDPG + HER training, top to bottom: epochs of cycles (collect episodes, then gradient updates), then
deterministic test episodes. Library pieces are TorchRL's: ``Collector``, storage, ``DDPGLoss`` (extended in
``loss.py``), ``SoftUpdate`` and the exploration modules; the loop is ours, in the style of CleanRL."""

from __future__ import annotations

import logging
import random
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.collectors import BaseCollector
from tqdm import tqdm

from lever_flow.agent import history
from lever_flow.agent.agent import Agent, check_finite, make_agent, make_replay, reward_fn_of
from lever_flow.agent.checkpoint import check_resumable
from lever_flow.agent.collectors import build_collector
from lever_flow.agent.config import AgentConfig, CollectorConfig
from lever_flow.agent.exploration import ExploringPolicy
from lever_flow.agent.her import relabel
from lever_flow.agent.networks import GoalPolicy
from lever_flow.threads import FairThreads

logging.getLogger("torchrl").setLevel(logging.WARNING)

EnvFactory = Callable[[], gym.Env]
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
    torch_threads: float = 1.0  # the updates' torch threads, mean over the epoch's cycles (threads.py)


@dataclass
class TrainResult:
    agent: Agent
    history: list[EpochMetrics] = field(default_factory=list)

    @property
    def success_rate(self) -> float:
        return self.history[-1].success_rate if self.history else 0.0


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
    see ``checkpoint.fine_tune_agent``), or on from a loaded checkpoint (which resumes exactly: its counters
    seed the episodes and its RNG states continue, so the same ``config`` gives the run an interruption broke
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
    fair = FairThreads(config.torch_threads) if config.adapt_threads else None
    make_env = history.env_factory(make_env, config.previous_actions)  # what the policy remembers, observed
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
            losses, threads_used = [], []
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
                if fair is not None:
                    threads_used.append(fair.adjust())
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
                torch_threads=float(np.mean(threads_used or [torch.get_num_threads()])),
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
