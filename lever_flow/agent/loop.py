"""DDPG + HER training, top to bottom: epochs of cycles (collect episodes, then gradient updates), then
deterministic test episodes. Library pieces are TorchRL's: ``Collector``, storage, ``DDPGLoss`` (extended in
``loss.py``), ``SoftUpdate`` and the exploration modules; the loop is ours, in the style of CleanRL."""

from __future__ import annotations

import logging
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
from lever_flow.agent.agent import Agent, check_finite, make_agent
from lever_flow.agent.checkpoint import check_resumable
from lever_flow.agent.collectors import build_collector
from lever_flow.agent.config import AgentConfig, CollectorConfig
from lever_flow.agent.exploration import ExploringPolicy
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


def epoch_test_seeds(config: AgentConfig, epoch: int) -> list[int]:
    """Seeds of the deterministic test episodes at the end of ``epoch``: seeds no training episode uses."""
    first = TEST_SEED_OFFSET + config.seed * 10_000 + epoch * config.test_episodes
    return list(range(first, first + config.test_episodes))


def epoch_metrics(
    agent: Agent, success: float, losses: list[dict[str, float]], times: dict[str, float], threads: list[int]
) -> EpochMetrics:
    """What the epoch just ended measured: ``times`` holds its seconds of collection, of updates and in
    all (``collect``, ``update``, ``epoch``), ``threads`` the updates' torch threads each cycle."""
    config = agent.config
    return EpochMetrics(
        epoch=agent.epoch,
        success_rate=success,
        critic_loss=mean_of(losses, "critic_loss"),
        actor_loss=mean_of(losses, "actor_loss"),
        q_mean=mean_of(losses, "q_mean"),
        env_steps=agent.env_steps,
        updates=agent.updates,
        env_steps_per_s=config.cycles_per_epoch
        * config.episodes_per_cycle
        * agent.horizon
        / max(times["collect"], 1e-9),
        updates_per_s=config.cycles_per_epoch * config.updates_per_cycle / max(times["update"], 1e-9),
        seconds=times["epoch"],
        bc_loss=mean_of(losses, "bc_loss"),
        bc_filter_rate=mean_of(losses, "bc_filter_rate"),
        torch_threads=float(np.mean(threads or [torch.get_num_threads()])),
    )


class ProgressBar:
    """The cycles' progress bar, showing the epoch, the last test success and the env steps a second."""

    def __init__(self, agent: Agent, show: bool):
        cycles = (agent.config.epochs - agent.epoch) * agent.config.cycles_per_epoch
        self.bar = tqdm(total=cycles, disable=not show, unit="cycle", leave=False)
        self.success, self.collected_before, self.first_step = 0.0, 0.0, agent.env_steps

    def cycle_done(self, agent: Agent, collected_this_epoch: float) -> None:
        steps_per_s = (agent.env_steps - self.first_step) / max(
            self.collected_before + collected_this_epoch, 1e-9
        )
        self.bar.update()
        self.bar.set_postfix(
            epoch=agent.epoch + 1, success=f"{self.success:.2f}", steps_per_s=f"{steps_per_s:.0f}"
        )

    def epoch_done(self, success: float, collected: float) -> None:
        self.success, self.collected_before = success, self.collected_before + collected

    def close(self) -> None:
        self.bar.close()


def start_collecting(make_env: EnvFactory, agent: Agent, collection: CollectorConfig):
    """The collector of ``train`` and its iterator of batches, built without moving torch's random stream
    (building it draws numbers); a prefetching one, whose worker runs ahead, is seeded here once."""
    rng = torch.get_rng_state()
    collector = make_collector(make_env, agent, collection)
    if collection.prefetches:
        collector.set_seed(agent.config.seed + agent.episodes)
    batches = iter(collector)
    torch.set_rng_state(rng)
    return collector, batches


# --- the loop ----------------------------------------------------------------------------------------


def train(
    make_env: EnvFactory,
    config: AgentConfig | None = None,
    *,
    agent: Agent | None = None,
    collection: CollectorConfig | None = None,
    on_epoch: Callable[[EpochMetrics, Agent], None] | None = None,
    progress: bool = True,
) -> TrainResult:
    """Train ``agent`` until it has ``config.epochs`` epochs: a fresh one (``make_agent``, the default), one
    fine-tuned from a checkpoint (``checkpoint.fine_tune_agent``) or one loaded to resume
    (``checkpoint.load_agent``: its counters seed the episodes and its random generators continue, so the
    same ``config`` gives the run an interruption broke off; a larger ``epochs`` trains it on).
    ``collection`` says where episodes are collected (default: in this process)."""
    config = config or (agent.config if agent is not None else AgentConfig())
    if agent is None:
        agent = fresh_agent(make_env, config)
    check_resumable(agent.config, config)
    agent.config = config  # its checkpoints record the run's epochs
    result = TrainResult(agent)
    if agent.epoch >= config.epochs:  # trained to its end already
        return result
    torch.set_num_threads(config.torch_threads)
    fair = FairThreads(config.torch_threads) if config.adapt_threads else None
    make_env = history.env_factory(make_env, config.previous_actions)  # what the policy remembers, observed
    test_envs = [make_env() for _ in range(config.test_episodes)]
    collection = collection or CollectorConfig()
    collector, batches = start_collecting(make_env, agent, collection)
    bar = ProgressBar(agent, progress)
    try:
        for _ in range(config.epochs - agent.epoch):
            epoch_start, times, losses, threads = time.perf_counter(), {"collect": 0.0, "update": 0.0}, [], []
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
                agent.update_normalizers(episodes)
                times["collect"] += time.perf_counter() - t
                # 3. gradient updates on relabelled batches, then the targets follow; neither replay nor
                # normaliser changes during the updates, so the cycle's batches are drawn and normalised
                # at once
                if fair is not None:
                    threads.append(fair.adjust())
                t = time.perf_counter()
                for batch in agent.sample(config.updates_per_cycle, config.batch_size).unbind(0):
                    losses.append(agent.update(batch))
                check_finite(losses[-1], agent)  # before a diverged policy collects or is saved
                agent.target_updater.step()
                times["update"] += time.perf_counter() - t
                # a prefetching worker collects all epoch long
                bar.cycle_done(
                    agent, time.perf_counter() - epoch_start if collection.prefetches else times["collect"]
                )
            if collection.prefetches:
                times["collect"] = time.perf_counter() - epoch_start
            # 4. deterministic test episodes on held-out seeds
            agent.epoch += 1
            success = evaluate(agent.policy, test_envs, epoch_test_seeds(config, agent.epoch))
            times["epoch"] = time.perf_counter() - epoch_start
            metrics = epoch_metrics(agent, success, losses, times, threads)
            result.history.append(metrics)
            bar.epoch_done(success, times["collect"])
            if on_epoch is not None:
                on_epoch(metrics, agent)
    finally:  # however it ends (a Ctrl-C, a full disk): the bar clears its line, the workers stop
        bar.close()
        collector.shutdown()
        for env in test_envs:
            env.close()
    return result


def fresh_agent(make_env: EnvFactory, config: AgentConfig) -> Agent:
    """``make_agent`` for the env ``make_env`` makes (closed once it has told the agent its sizes)."""
    env = make_env()
    try:
        return make_agent(env, config)
    finally:
        env.close()
