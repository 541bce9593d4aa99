"""Checkpoints: an agent saved whole (networks, optimisers, counters, random generators, and its replay if
asked) as tensors and plain values only, loaded to resume or fine-tune, or read for its policy alone; and
the policy saved alone (``save_policy``), as the logged policy model carries it."""

from __future__ import annotations

import io
import math
import os
import pickle
import random
from dataclasses import asdict, fields
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from lever_flow.agent import history
from lever_flow.agent.agent import Agent, reward_fn_of, seed_everything
from lever_flow.agent.config import AgentConfig
from lever_flow.agent.networks import StatePolicy, make_state_policy

AGENT_SETTINGS = frozenset(f.name for f in fields(AgentConfig))


class CheckpointError(ValueError):
    """A file that is not a lever-flow checkpoint."""


CHECKPOINT_KEYS = ("config", "sizes", "reward_range", "loss", "observation_normalizer", "goal_normalizer")
POLICY_KEYS = ("config", "sizes", "policy")  # a policy file's (``save_policy``)


def read_checkpoint(path: str | Path, keys: tuple[str, ...] = CHECKPOINT_KEYS) -> dict:
    """The state ``save_checkpoint`` (or, with ``keys=POLICY_KEYS``, ``save_policy``) wrote to ``path``; a
    ``CheckpointError`` naming the file if it is not one."""
    if not Path(path).is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    try:  # tensors and plain values only: a checkpoint from a shared store never runs code
        state = torch.load(path, weights_only=True)
    except pickle.UnpicklingError as error:
        if "Unsupported global" not in str(error):  # not a pickle of objects: not a checkpoint at all
            raise CheckpointError(f"{path}: not a lever-flow checkpoint (UnpicklingError)") from None
        raise CheckpointError(  # lever-flow writes tensors and plain values only: the rest was planted
            f"{path}: holds objects other than tensors and plain values, which are not loaded"
        ) from None
    except Exception as error:  # the unpickler fails on other files with whatever it met first
        raise CheckpointError(f"{path}: not a lever-flow checkpoint ({type(error).__name__})") from None
    _require(path, state, keys)
    return state


def _require(path: str | Path, state, keys: tuple[str, ...]) -> None:
    missing = [key for key in keys if not isinstance(state, dict) or key not in state]
    if missing:
        raise CheckpointError(f"{path}: not a lever-flow checkpoint (it has no {', '.join(missing)})")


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


def checkpoint_state(agent: Agent, include_replay: bool = False) -> dict:
    """Everything ``agent`` needs to resume, as tensors and plain values (what ``read_checkpoint`` accepts);
    with ``include_replay``, its replay and its upstream stage's too."""
    state = {
        "config": asdict(agent.config),
        "sizes": (agent.observation_size, agent.goal_size, agent.action_size, agent.horizon),
        "reward_range": agent.reward_range,
        "loss": agent.loss.state_dict(),  # actor, critic and their targets
        "observation_normalizer": agent.observation_normalizer.state_dict(),
        "goal_normalizer": agent.goal_normalizer.state_dict(),
        "actor_optimizer": agent.actor_optimizer.state_dict(),
        "critic_optimizer": agent.critic_optimizer.state_dict(),
        "counters": {
            "epoch": agent.epoch,
            "env_steps": agent.env_steps,
            "updates": agent.updates,
            "episodes": agent.episodes,
        },
        "rng": {
            "torch": torch.get_rng_state(),
            "replay": agent.replay_generator.get_state(),
            "numpy": numpy_rng_to_plain(np.random.get_state()),
            "python": random.getstate(),  # a tuple of ints: plain
        },
    }
    if include_replay:
        state["replay"] = agent.replay.episodes().to_dict()
    if include_replay and agent.upstream_replay is not None:
        state["upstream_replay"] = agent.upstream_replay.episodes().to_dict()
    return state


def restore(agent: Agent, state: dict) -> None:
    """``agent`` as ``checkpoint_state`` saw it, its random generators (and the process's) and its own
    replay included (its upstream replay is built with it: ``load_agent``)."""
    agent.load_networks(state)
    agent.actor_optimizer.load_state_dict(state["actor_optimizer"])
    agent.critic_optimizer.load_state_dict(state["critic_optimizer"])
    for name, value in state["counters"].items():
        setattr(agent, name, value)
    torch.set_rng_state(state["rng"]["torch"])
    agent.replay_generator.set_state(state["rng"]["replay"])
    np.random.set_state(numpy_rng_from_plain(state["rng"]["numpy"]))
    random.setstate(state["rng"]["python"])
    if "replay" in state:
        agent.replay.extend(episodes_from_plain(state["replay"]))


def save_checkpoint(agent: Agent, path: str | Path, include_replay: bool = False) -> None:
    """Write the checkpoint whole or not at all: a Ctrl-C while writing leaves the previous one."""
    path = Path(path)
    partial = path.with_name(f".{path.name}.partial")
    # serialised in memory first: torch's own file writer reports a full disk as a cryptic RuntimeError
    serialised = io.BytesIO()
    torch.save(checkpoint_state(agent, include_replay), serialised)
    try:
        partial.write_bytes(serialised.getbuffer())
        os.replace(partial, path)
    except OSError as error:
        raise OSError(error.errno, f"cannot write the checkpoint: {error.strerror}", str(path)) from None
    finally:
        partial.unlink(missing_ok=True)


def load_agent(
    path: str | Path,
    env: gym.Env,
    config: AgentConfig | None = None,
    demonstrations: TensorDictBase | None = None,
) -> Agent:
    """The agent a checkpoint saved, to train on in ``env`` (whose reward its replays relabel with): it
    resumes the random generators of the process too. ``demonstrations`` are the ones it trained with
    (checkpoints do not hold them)."""
    state = read_checkpoint(path)
    agent = Agent(
        config or _saved_config(state, path),
        *_saved_sizes(state, path),
        _saved_reward_range(state, path),
        reward_fn_of(env),
        upstream_episodes=episodes_from_plain(state.get("upstream_replay")),
        demonstrations=demonstrations,
    )
    restore(agent, state)
    return agent


def _saved_config(state: dict, path: str | Path = "the checkpoint") -> AgentConfig:
    """The settings a checkpoint or policy file was saved with; a ``CheckpointError`` naming the file and
    the setting if they are not settings lever-flow could have written (a damaged or tampered file)."""
    config = state["config"]
    if not isinstance(config, dict):
        raise CheckpointError(f"{path}: config is {type(config).__name__}, not the agent's settings")
    unknown = sorted(str(key) for key in config if key not in AGENT_SETTINGS)
    if unknown:
        raise CheckpointError(f"{path}: config has settings the agent does not know: {', '.join(unknown)}")
    saved = dict(config)
    if not isinstance(saved.get("hidden_sizes"), (list, tuple)):
        raise CheckpointError(
            f"{path}: config.hidden_sizes={saved.get('hidden_sizes')!r} is not a list of sizes"
        )
    try:
        return AgentConfig(**{**saved, "hidden_sizes": tuple(saved["hidden_sizes"])})
    except (TypeError, ValueError) as error:  # AgentConfig names the setting and its value
        raise CheckpointError(f"{path}: config: {str(error).splitlines()[0]}") from None


SIZE_BOUNDS = (1_000, 100, 100, 10_000)  # at most: observation, goal and action entries, steps an episode


def _saved_sizes(state: dict, path: str | Path) -> tuple[int, int, int, int]:
    """(observation, goal, action, horizon) of a checkpoint or policy file, checked as ``_saved_config``."""
    sizes = state["sizes"]
    if not (
        isinstance(sizes, (list, tuple))
        and len(sizes) == len(SIZE_BOUNDS)
        and all(type(size) is int and 1 <= size <= most for size, most in zip(sizes, SIZE_BOUNDS))
    ):
        raise CheckpointError(
            f"{path}: sizes={sizes!r}: expected (observation, goal, action, horizon), whole numbers from 1 "
            f"to {SIZE_BOUNDS}"
        )
    return tuple(sizes)


def _saved_reward_range(state: dict, path: str | Path) -> tuple[float, float]:
    """(lowest, highest) reward of the env a checkpoint trained on, checked as ``_saved_config``."""
    saved = state["reward_range"]
    if not (
        isinstance(saved, (list, tuple))
        and len(saved) == 2
        and all(type(r) is float and math.isfinite(r) for r in saved)
        and saved[0] <= saved[1]
    ):
        raise CheckpointError(f"{path}: reward_range={saved!r}: expected (lowest, highest), finite numbers")
    return tuple(saved)


def save_policy(agent: Agent, path: str | Path) -> None:
    """The policy artefact alone, as tensors and plain values: the agent's settings and sizes and the
    ``StatePolicy``'s weights and normaliser statistics (no critic, optimisers or replay)."""
    sizes = (agent.observation_size, agent.goal_size, agent.action_size, agent.horizon)
    torch.save(
        {"config": asdict(agent.config), "sizes": sizes, "policy": agent.state_policy().state_dict()}, path
    )


def _no_reward(achieved: torch.Tensor, desired: torch.Tensor) -> torch.Tensor:
    raise RuntimeError("an agent read for its policy alone knows no env's reward to train with")


def load_policy(path: str | Path) -> StatePolicy:
    """The policy artefact (state -> action) of a policy file or of a whole checkpoint, for inference,
    leaving the process's random generators as they were (building the networks draws initial weights;
    the saved ones replace them)."""
    state = read_checkpoint(path, keys=("config", "sizes"))
    whole = "policy" not in state
    _require(path, state, CHECKPOINT_KEYS if whole else POLICY_KEYS)
    config, sizes = _saved_config(state, path), _saved_sizes(state, path)
    with torch.random.fork_rng(devices=[]):
        if whole:
            agent = Agent(config, *sizes, _saved_reward_range(state, path), _no_reward)
        else:
            observation_size, goal_size, action_size, _ = sizes
            policy = make_state_policy(
                observation_size,
                goal_size,
                action_size,
                config.hidden_sizes,
                config.norm_clip,
                config.norm_eps,
                config.previous_actions * action_size,
            )
    if whole:
        try:
            agent.load_networks(state)
        except (RuntimeError, TypeError, KeyError, AttributeError) as error:
            first = str(error).strip().splitlines()[0]
            raise CheckpointError(f"{path}: its networks do not fit its settings ({first})") from None
        return agent.state_policy()
    try:
        policy.load_state_dict(state["policy"])
    except (RuntimeError, TypeError) as error:  # tensors of other names or shapes than its settings make
        first = str(error).strip().splitlines()[0]
        raise CheckpointError(f"{path}: its policy does not fit its settings ({first})") from None
    return policy


def fine_tune_agent(
    path: str | Path, config: AgentConfig, env: gym.Env, demonstrations: TensorDictBase | None = None
) -> Agent:
    """A new agent for ``env`` that starts from a checkpoint's networks, targets and normalisers, with
    fresh optimisers at ``config``'s learning rates, an empty replay buffer, its own counters and every
    random stream seeded with ``config.seed``; with ``config.upstream_replay_share`` it also draws on the
    checkpoint's replay, and with ``demonstrations`` on those (its normalisers have seen them). With more
    ``previous_actions`` than the checkpoint's, the new inputs start with zero weights: the fine-tune
    starts from the very policy it was given."""
    state = read_checkpoint(path)
    saved_config = _saved_config(state, path)
    saved = saved_config.previous_actions
    if config.previous_actions < saved:
        raise CheckpointError(
            f"{path}: previous_actions={config.previous_actions}: the checkpoint's policy reads its last "
            f"{saved} actions; a fine-tune may add to its memory, not take from it"
        )
    if config.algorithm != saved_config.algorithm:  # TD3's twin critics have no DDPG weights to start from
        raise CheckpointError(
            f"{path}: algorithm={config.algorithm}: the checkpoint was trained with "
            f"{saved_config.algorithm}, whose critics it cannot start from; fine-tune with "
            f"algorithm: {saved_config.algorithm}"
        )
    observation_size, goal_size, action_size, horizon = _saved_sizes(state, path)
    added = (config.previous_actions - saved) * action_size
    upstream = None
    if config.upstream_replay_share > 0:
        if "replay" not in state:
            raise ValueError(
                f"{path}: upstream_replay_share={config.upstream_replay_share} needs a checkpoint "
                "saved with its replay buffer, and this one has none"
            )
        upstream = episodes_from_plain(state["replay"])
        if added:  # as the fine-tune's own observations read: with the actions taken before
            upstream = history.episodes_with_actions(upstream, config.previous_actions, saved)
    agent = Agent(
        config,
        observation_size + added,
        goal_size,
        action_size,
        horizon,
        _saved_reward_range(state, path),
        reward_fn_of(env),
        upstream_episodes=upstream,
        demonstrations=demonstrations,
    )
    agent.load_networks(history.with_inputs(state, observation_size, added) if added else state)
    seed_everything(config.seed)
    if demonstrations is not None:
        agent.update_normalizers(demonstrations)
    return agent


# Settings a run may change between its checkpoints: how long it trains and on how many threads.
RESUMABLE_CHANGES = ("epochs", "torch_threads", "adapt_threads")


def check_resumable(trained: AgentConfig, config: AgentConfig) -> None:
    """ValueError unless ``config`` trains on what ``trained`` made, changing only ``RESUMABLE_CHANGES``."""
    for name in (f.name for f in fields(trained)):
        now, then = getattr(config, name), getattr(trained, name)
        if name not in RESUMABLE_CHANGES and now != then:
            raise ValueError(
                f"{name}={now!r}: the agent was trained with {name}={then!r}; training "
                f"on may change only {' and '.join(RESUMABLE_CHANGES)} (fine-tuning starts afresh from it)"
            )
