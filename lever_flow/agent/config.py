"""Every default of the agent in one place (docs/agent.md): the paper's table, the HER reference code's."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from pydantic import StrictInt  # workflow files: YAML's true/false are not the integers 1/0

CollectorBackend = Literal["local", "multiprocess", "ray", "background"]
COLLECTOR_BACKENDS: tuple[str, ...] = CollectorBackend.__args__


@dataclass(frozen=True)
class DemonstrationConfig:
    """Learning from the scripted oracle's demonstrations (Nair et al. 2018): a ``demonstrate`` stage records
    ``episodes``; a train stage that needs it draws ``batch_share`` of every batch from them and adds the
    Q-filtered behaviour-cloning loss, weighted ``bc_weight``, to the actor's."""

    __pydantic_config__ = {"extra": "forbid", "allow_inf_nan": False}

    episodes: StrictInt = 100  # oracle episodes the demonstrate stage records
    batch_share: float = 0.25  # share of every batch drawn from the demonstrations, HER-relabelled too
    bc_weight: float = 1.0  # weight of the Q-filtered behaviour cloning in the actor's loss
    # clone only where the critic rates the demonstrated action above the actor's (Nair et al.); off, every
    # demonstration row is cloned (a critic that is wrong far from any reward cannot veto it there)
    q_filter: bool = True

    def __post_init__(self):
        if not 1 <= self.episodes <= 100_000:
            raise ValueError(f"episodes={self.episodes} must be 1 to 100,000")
        if not 0.0 < self.batch_share < 1.0:  # NaN too
            raise ValueError(f"batch_share={self.batch_share} must be in (0, 1)")
        if not (self.bc_weight >= 0.0 and math.isfinite(self.bc_weight)):
            raise ValueError(f"bc_weight={self.bc_weight} must be finite and not negative")


# upper bounds of AgentConfig's counts: a mistyped 1e9 would allocate for minutes, then fail
COUNT_BOUNDS = {
    "batch_size": 65_536,
    "buffer_size": 100_000_000,
    "updates_per_cycle": 100_000,
    "episodes_per_cycle": 10_000,
    "epochs": 100_000,
    "episodes_per_epoch": 100_000,
    "test_episodes": 1_000,
    "torch_threads": 256,
}


MAX_PREVIOUS_ACTIONS = 10  # 0.5 s of memory at 20 Hz


@dataclass(frozen=True)
class AgentConfig:
    """DDPG + HER hyperparameters and the training budget."""

    # workflow files: unknown keys, NaN and infinities are errors
    __pydantic_config__ = {"extra": "forbid", "allow_inf_nan": False}

    algorithm: str = "ddpg"  # or "td3": twin critics, target policy smoothing, delayed actor updates
    lr_actor: float = 1e-3  # 8e-4 in the fine-tune simulator
    lr_critic: float = 1e-3
    gamma: float = 0.98  # discount; targets are clipped to [-1/(1-gamma), 0]
    action_l2: float = 1.0  # weight of the actor's mean squared action penalty
    # ...on the gripper command (the paper's lambda is on all four): only its sign matters (>= 0 opens), and
    # the penalty holds it near 0, where a small change of state flips open and close
    gripper_action_l2: float = 1.0
    noise_eps: float = 0.2  # std of Gaussian exploration noise on the actor's action
    random_eps: float = 0.18  # probability of a uniformly random action instead
    # n-step returns (ours; DDPGfD's, Vecerik et al. 2017): each target sums n rewards before it
    # bootstraps, so value reaches a home start 40-60 steps before its reward in 1/n the target updates
    n_step: StrictInt = 1
    replay_k: StrictInt = 4  # HER "future" relabelling: k relabelled per real goal, ratio k/(k+1) = 0.8
    batch_size: StrictInt = 256
    hidden_sizes: tuple[StrictInt, ...] = (256, 256, 256)  # actor 20->256->256->256->4, critic 24->...->1
    polyak: float = 0.95  # target networks keep this fraction at each cycle's update
    buffer_size: StrictInt = 1_000_000  # transitions
    updates_per_cycle: StrictInt = 40  # gradient steps after each cycle's episodes
    episodes_per_cycle: StrictInt = 2
    epochs: StrictInt = 50
    episodes_per_epoch: StrictInt = 30  # the paper: 50 x 30 = 1500 training episodes
    test_episodes: StrictInt = 10  # deterministic, per epoch: success_rate
    # fine-tuning (ours): this share of every batch comes from the upstream stage's replay, the episodes of
    # the simulator it was trained in (RLPD's symmetric sampling), so the critic is not refit to the
    # first few episodes of the new simulator alone; needs a checkpoint saved with its replay
    upstream_replay_share: float = 0.0
    # learning from demonstrations (ours, after Nair et al. 2018): used when a demonstrate stage is needed
    demonstrations: DemonstrationConfig = DemonstrationConfig()
    norm_clip: float = 5.0  # normalised inputs are clipped to +-norm_clip
    norm_eps: float = 0.01  # floor on the normaliser's std
    td3_policy_noise: float = 0.2  # td3: std of the noise on the target action...
    td3_noise_clip: float = 0.5  # ...clipped to this
    td3_actor_delay: StrictInt = 2  # td3: one actor update per this many critic updates
    # the policy's memory (agent/history.py): its last this many actions in its input, newest first, so a
    # late action is observable; 0 keeps the paper's 20-dim state
    previous_actions: StrictInt = 0
    seed: StrictInt = 0
    torch_threads: StrictInt = 2  # at most; with adapt_threads, fewer while other processes use the cores
    adapt_threads: bool = True  # lever_flow/threads.py: the same learning, a fair share of a shared CPU

    def __post_init__(self):
        if isinstance(self.demonstrations, dict):  # as ``asdict`` writes it (checkpoints) or a script's YAML
            object.__setattr__(self, "demonstrations", DemonstrationConfig(**self.demonstrations))
        if self.algorithm not in ("ddpg", "td3"):
            raise ValueError(f"algorithm={self.algorithm!r} is not one of ddpg, td3")
        positive = (
            *("lr_actor", "lr_critic", "batch_size", "epochs", "episodes_per_epoch", "episodes_per_cycle"),
            *("updates_per_cycle", "test_episodes", "buffer_size", "torch_threads"),
        )
        for name in positive:
            if getattr(self, name) <= 0:
                raise ValueError(f"{name}={getattr(self, name)} must be positive")
        if not 0.0 < self.gamma < 1.0:
            raise ValueError(f"gamma={self.gamma} must be in (0, 1)")
        for name in ("polyak", "noise_eps", "random_eps"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name}={getattr(self, name)} must be in [0, 1]")
        for name, most in COUNT_BOUNDS.items():
            if getattr(self, name) > most:
                value = getattr(self, name)
                raise ValueError(f"{name}={value} is more than {most:,} (a bound against typos)")
        if not all(1 <= size <= 4096 for size in self.hidden_sizes):  # none: a linear network
            raise ValueError(f"hidden_sizes={self.hidden_sizes} must be 1 to 4096 units per layer")
        for name in ("action_l2", "gripper_action_l2"):
            if not (getattr(self, name) >= 0.0 and math.isfinite(getattr(self, name))):
                raise ValueError(f"{name}={getattr(self, name)} must be finite and not negative")
        if not 0 <= self.previous_actions <= MAX_PREVIOUS_ACTIONS:
            raise ValueError(f"previous_actions={self.previous_actions} must be 0 to {MAX_PREVIOUS_ACTIONS}")
        if self.seed < 0:  # numpy and gymnasium take seeds in [0, 2**32)
            raise ValueError(f"seed={self.seed} must not be negative")
        if not 0.0 <= self.upstream_replay_share < 1.0:
            raise ValueError(f"upstream_replay_share={self.upstream_replay_share} must be in [0, 1)")
        if not 1 <= self.n_step <= 1_000:
            raise ValueError(f"n_step={self.n_step} must be 1 to 1,000")
        if self.n_step > 1 and self.algorithm != "ddpg":
            raise ValueError(f"n_step={self.n_step} needs algorithm ddpg (td3 bootstraps one step)")
        if self.episodes_per_epoch % self.episodes_per_cycle:
            raise ValueError(
                f"episodes_per_epoch={self.episodes_per_epoch} is not a multiple of "
                f"episodes_per_cycle={self.episodes_per_cycle}"
            )

    def batch_rows(
        self, batch_size: int, *, upstream: bool = False, demonstrations: bool = False
    ) -> tuple[int, int, int]:
        """Rows of a batch of ``batch_size`` from the agent's own replay, from the upstream stage's (when it
        draws on one) and from the demonstrations (when it has them): the shares, rounded, computed here."""
        prior = round(self.upstream_replay_share * batch_size) if upstream else 0
        shown = round(self.demonstrations.batch_share * batch_size) if demonstrations else 0
        return batch_size - prior - shown, prior, shown

    def check_demonstration_share(self, *, upstream: bool) -> None:
        """ValueError unless batches with demonstrations (and the upstream replay) keep rows of each."""
        share = self.demonstrations.batch_share
        if upstream and self.upstream_replay_share + share >= 1.0:
            raise ValueError(
                f"demonstrations.batch_share={share} and upstream_replay_share={self.upstream_replay_share} "
                "leave no share of the batch to the stage's own episodes (their sum must be less than 1)"
            )
        own, _, shown = self.batch_rows(self.batch_size, upstream=upstream, demonstrations=True)
        if own < 1 or shown < 1:
            raise ValueError(
                f"demonstrations.batch_share={share} of batch_size={self.batch_size} rounds to {shown} "
                f"demonstration rows and {own} of the stage's own (each needs at least 1)"
            )

    @property
    def relabel_ratio(self) -> float:
        return self.replay_k / (self.replay_k + 1)

    @property
    def cycles_per_epoch(self) -> int:
        return self.episodes_per_epoch // self.episodes_per_cycle


@dataclass(frozen=True)
class CollectorConfig:
    """Where a train stage's episodes are collected: ``local``, in the training process (TorchRL's
    ``Collector``); ``multiprocess``, in ``workers`` processes (``MultiSyncCollector``); ``ray``, in
    ``workers`` Ray actors on a local Ray instance (``RayCollector``). The episodes of a cycle are split
    evenly over the workers. ``background``: one worker process collects the next cycle's episodes while
    the training process updates on the last ones (``AsyncCollector``), so they come from the policy
    one cycle older; it is seeded once, so a resumed run does not repeat the episodes exactly."""

    __pydantic_config__ = {"extra": "forbid", "allow_inf_nan": False}

    workers: StrictInt = 1
    backend: CollectorBackend = "local"

    def __post_init__(self):
        if self.backend not in COLLECTOR_BACKENDS:
            raise ValueError(f"backend={self.backend!r} is not one of {', '.join(COLLECTOR_BACKENDS)}")
        if not 1 <= self.workers <= 256:
            raise ValueError(f"workers={self.workers} must be 1 to 256")
        if self.backend == "local" and self.workers != 1:
            raise ValueError(
                f"workers={self.workers} needs backend multiprocess or ray (local is one process)"
            )
        if self.backend == "background" and self.workers != 1:
            raise ValueError(f"workers={self.workers}: backend background has one worker process")

    @property
    def prefetches(self) -> bool:
        """Whether the next cycle's episodes are collected while the current cycle trains."""
        return self.backend == "background"

    def episodes_per_worker(self, episodes_per_cycle: int) -> int:
        if episodes_per_cycle % self.workers:
            raise ValueError(
                f"episodes_per_cycle={episodes_per_cycle} cannot be split evenly over workers={self.workers}"
            )
        return episodes_per_cycle // self.workers
