"""TorchRL's collectors for one cycle's episodes, in the training process or split over workers.

Whatever the backend, a batch is whole episodes: each worker steps a ``GoalEnvBatch`` of its share of the
cycle's episodes for one horizon from a reset (``reset_at_each_iter``), so HER only ever sees complete
trajectories. Workers act with the training policy's latest weights: the collectors send them before each
batch (``update_policy_weights_``); the ``background`` worker, which collects while the training runs, gets
them when it hands a batch over. ``set_seed(s)`` seeds every worker's envs and exploration noise.
"""

from __future__ import annotations

import functools
import os
import sys
from collections.abc import Callable

import gymnasium as gym
import torch
from tensordict.nn import TensorDictModule
from torchrl.collectors import AsyncCollector, BaseCollector, Collector, MultiSyncCollector
from torchrl.weight_update import SharedMemWeightSyncScheme

from lever_flow.agent.config import CollectorConfig
from lever_flow.agent.goal_env_batch import GoalEnvBatch


class SeededCollector(Collector):
    """TorchRL's ``Collector`` whose ``set_seed`` also seeds its process's torch generator (the
    exploration noise), as TorchRL's multi-process workers do; a Ray actor's ``Collector`` does not, so
    every actor would draw the same noise."""

    def set_seed(self, seed: int, static_seed: bool = False) -> int:
        torch.manual_seed(seed)
        return super().set_seed(seed, static_seed)


def build_collector(
    make_env: Callable[[], gym.Env],
    policy: TensorDictModule,
    episodes: int,
    horizon: int,
    config: CollectorConfig,
    torch_threads: int,
) -> BaseCollector:
    """A collector of ``episodes`` whole episodes per batch, on ``config``'s backend and workers."""
    envs = functools.partial(GoalEnvBatch, make_env, config.episodes_per_worker(episodes))
    common = {"frames_per_batch": episodes * horizon, "reset_at_each_iter": True}
    if config.backend == "local":
        # rows are whole episodes by construction (as_episodes checks): trajectory ids would cost ~7% of a
        # collected step
        return Collector(
            envs(),
            policy,
            total_frames=-1,
            auto_register_policy_transforms=False,
            track_traj_ids=False,
            **common,
        )
    processes = {
        "num_threads": torch_threads,  # the training process keeps its threads (the default takes them)
        "update_at_each_batch": True,
        # workers act with a copy of the weights, refreshed before each batch, not the live tensors
        "weight_sync_schemes": {"policy": SharedMemWeightSyncScheme(atomic=True)},
        "auto_register_policy_transforms": False,
    }
    if config.backend == "multiprocess":
        return MultiSyncCollector(
            [envs] * config.workers,
            policy,
            total_frames=-1,
            cat_results="stack",  # [workers, episodes per worker, horizon]
            **processes,
            **common,
        )
    if config.backend == "background":
        # one worker: it gets the weights and starts the next batch as soon as it hands one over, so
        # batch k+1 is collected with the weights the training had when batch k arrived
        return AsyncCollector(envs, policy, total_frames=-1, **processes, **common)
    from torchrl.collectors.distributed import RayCollector  # imports Ray: only when asked for

    collector = RayCollector(
        [envs] * config.workers,
        policy,
        total_frames=sys.maxsize,  # torchrl 0.15's RayCollector stops at once on its documented -1
        collector_class=SeededCollector,
        collector_kwargs={"auto_register_policy_transforms": False},
        sync=True,
        update_after_each_batch=True,
        remote_configs={"num_cpus": 1},  # the default also asks 2 GiB of Ray memory per actor
        ray_init_config={
            "num_cpus": config.workers,
            "include_dashboard": False,
            "log_to_driver": False,  # each actor prints its collector; errors still reach us via ray.get
            # actors import what this process imports, as spawned worker processes do
            "runtime_env": {"env_vars": {"PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}},
        },
        **common,
    )
    collector.update_policy_weights_()  # connects the weight sync before the first batch
    return collector
