"""The scripted oracle's episodes as demonstrations for the agent (Nair et al. 2018): recorded in the layout
the collector gives the HER replay, saved and loaded as one ``.npz`` of plain arrays (no pickle).

Each episode is stepped by a ``GoalEnvBatch`` of one env, as the collector steps training episodes, so the
demonstrations are a TensorDict [episodes, horizon] with the keys, shapes and dtypes of ``as_episodes``'s.
"""

from __future__ import annotations

import time
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tqdm import tqdm

from envs.oracle import OracleController
from envs.task import success
from lever_flow.agent.goal_env_batch import GoalEnvBatch
from lever_flow.agent.her import TRANSITION_KEYS

EPISODES_PREFIX = "episodes."  # + the TensorDict key, dotted: an array [episodes, horizon, ...]
SUMMARY_ARRAYS = ("seeds", "starts", "final_errors", "successes")  # one entry per episode


@dataclass
class Demonstrations:
    """Whole oracle episodes [n, horizon] and what each achieved."""

    episodes: TensorDictBase  # as the collector's (``as_episodes``): observation, action, ("next", ...), ...
    seeds: np.ndarray  # (n,) int64: the reset seed of each episode
    starts: np.ndarray  # (n,) str: how each started (envs.task.START_KINDS)
    final_errors: np.ndarray  # (n,) float32: |lever angle - goal| at the last state, rad
    successes: np.ndarray  # (n,) bool: within the task's threshold at the last state (reward 0)
    seconds: float = float("nan")  # wall time of recording them (not saved)

    @property
    def success_rate(self) -> float:
        return float(self.successes.mean())

    def arrays(self) -> dict[str, np.ndarray]:
        """The episodes' arrays by dotted key (``next.observation``), as file and dataset hold them."""
        return {".".join(_key(key)): value.numpy() for key, value in self.episodes.items(True, True)}

    def save(self, path: str | Path) -> None:
        np.savez_compressed(
            path,
            **{EPISODES_PREFIX + key: value for key, value in self.arrays().items()},
            **{name: getattr(self, name) for name in SUMMARY_ARRAYS},
        )

    @classmethod
    def load(cls, path: str | Path) -> Demonstrations:
        """What ``save`` wrote; a ValueError naming the file if it is not that."""
        if not zipfile.is_zipfile(path):  # an .npz is a zip of .npy files
            raise ValueError(f"{path}: not a demonstrations file (not an .npz archive)")
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {name: data[name] for name in data.files}
        except (OSError, ValueError) as error:  # not numpy's arrays, or arrays of objects (pickles)
            raise ValueError(f"{path}: not a demonstrations file ({error})") from None
        episodes = {
            tuple(name.removeprefix(EPISODES_PREFIX).split(".")): torch.from_numpy(value)
            for name, value in arrays.items()
            if name.startswith(EPISODES_PREFIX)
        }
        missing = [".".join(_key(k)) for k in (*TRANSITION_KEYS, "achieved_goal") if _key(k) not in episodes]
        missing += [name for name in SUMMARY_ARRAYS if name not in arrays]
        if missing:
            raise ValueError(f"{path}: not a demonstrations file (it has no {', '.join(missing)})")
        shape = episodes[("observation",)].shape[:2]  # [episodes, horizon]
        nested = TensorDict({}, batch_size=shape)
        for key, value in episodes.items():
            if value.shape[:2] != shape:
                raise ValueError(
                    f"{path}: not a demonstrations file ({'.'.join(key)} is shaped {list(value.shape)}, "
                    f"the observations {list(shape)})"
                )
            nested.set(key, value)
        return cls(nested, *(arrays[name] for name in SUMMARY_ARRAYS))


def _key(key: str | tuple[str, ...]) -> tuple[str, ...]:
    return key if isinstance(key, tuple) else (key,)


def record(make_env: Callable[[], gym.Env], seeds: Sequence[int], *, progress: bool = True) -> Demonstrations:
    """One oracle episode per seed in ``make_env``'s env (the oracle reads the observation only, and plans
    with the env's own task); a progress bar with the success rate so far unless ``progress`` is False."""
    start = time.perf_counter()
    env = GoalEnvBatch(make_env, 1)
    lever_env = env.envs[0].unwrapped
    task = lever_env.config
    oracle = OracleController(task)

    def act(tensordict: TensorDictBase) -> TensorDictBase:
        observation = {key: tensordict.get(key)[0].numpy() for key in ("observation", "desired_goal")}
        return tensordict.set("action", torch.as_tensor(oracle(observation)).unsqueeze(0))

    episodes, starts, errors, successes = [], [], [], []
    bar = tqdm(seeds, disable=not progress, unit="episode", leave=False, desc="demonstrations")
    try:
        for seed in bar:
            env.set_seed(seed, static_seed=True)  # the next reset's seed
            oracle.reset()
            # [1, horizon]; it stops at the episode's end (the env truncates it there), never resetting
            episode = env.rollout(task.horizon, act, break_when_any_done=True)
            episodes.append(episode[0])
            last = episode[0, -1]
            error = float((last.get(("next", "achieved_goal")) - last.get(("next", "desired_goal"))).abs()[0])
            starts.append(lever_env.episode.start)
            errors.append(error)
            successes.append(bool(success(error, task.success_threshold)))
            bar.set_postfix(success=f"{np.mean(successes):.2f}")
    finally:
        bar.close()
        env.close()
    return Demonstrations(
        episodes=torch.stack(episodes),
        seeds=np.asarray(seeds, dtype=np.int64),
        starts=np.asarray(starts),
        final_errors=np.asarray(errors, dtype=np.float32),
        successes=np.asarray(successes),
        seconds=time.perf_counter() - start,
    )
