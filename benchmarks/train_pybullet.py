"""DDPG + HER in PyBullet on the paper's budget (50 epochs x 30 episodes), against its floor.

    python benchmarks/train_pybullet.py [--seeds 3] [--first-seed 0] [--epochs 50] [--eval-episodes 100]
                                        [--algorithm td3] [--collector background --torch-threads 1]
                                        [--collector multiprocess --workers 2] [--held-out-every 10]

For each seed: success rate per epoch (10 deterministic test episodes), wall time, env steps/s and
updates/s, then success on 100 held-out seeded episodes (half from a grasping start, as in training), and
how the failures failed: ``reached`` is the share of episodes whose lever was within the threshold at some
step, ``near`` the share that failed within twice the threshold.
In the same run it measures the floor: a bare PyTorch update of the same networks on a batch of the same
size (no TorchRL, no replay), timed after every epoch as one bare cycle (a cycle's physics, then its
updates) so that machine drift hits it as it hits the run, and the bare physics of the same env steps: the
run's own ``sim.step`` time (``PhysicsClock``; with workers in other processes, the bare cycle's physics).
Targets (issue #4): median held-out success >= 0.95, the budget in <= 10 minutes, wall time <= 1.15 x the
floor. Prints a table and a final JSON line. ``--held-out-every N`` also scores the held-out episodes every N
epochs (a learning curve on 100 episodes instead of 10; the time it takes is not counted in the wall time).
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import functools
import json
import time
from pathlib import Path

import numpy as np
import torch
from transfer import positive, pretrained_file

from envs.pybullet_sim import LeverPyBulletEnv
from envs.task import REWARD_RANGE, TaskConfig
from lever_flow.agent.agent import adam
from lever_flow.agent.checkpoint import save_checkpoint
from lever_flow.agent.config import COLLECTOR_BACKENDS, AgentConfig, CollectorConfig
from lever_flow.agent.loop import held_out_seeds, train
from lever_flow.agent.loss import target_clip
from lever_flow.agent.networks import Actor, Critic
from lever_flow.episodes.record import run_episodes, summary


class BareUpdate:
    """A critic and actor update of the same networks and batch size in plain PyTorch (no TorchRL, no
    replay)."""

    def __init__(self, config: AgentConfig):
        self.config = config
        self.actor, self.critic = Actor(19, 1, 4, config.hidden_sizes), Critic(19, 1, 4, config.hidden_sizes)
        self.actor_target, self.critic_target = copy.deepcopy(self.actor), copy.deepcopy(self.critic)
        self.actor_opt = adam(self.actor.parameters(), config.lr_actor)
        self.critic_opt = adam(self.critic.parameters(), config.lr_critic)
        b = config.batch_size
        self.batch = (
            torch.randn(b, 19),
            torch.randn(b, 1),
            torch.rand(b, 4) * 2 - 1,
            -torch.rand(b, 1),
            torch.randn(b, 19),
        )
        for _ in range(10):  # warm up
            self.update()

    def update(self) -> None:
        config, actor, critic = self.config, self.actor, self.critic
        obs, goal, action, reward, next_obs = self.batch
        with torch.no_grad():
            next_q = self.critic_target(next_obs, goal, self.actor_target(next_obs, goal))
            target = (reward + config.gamma * next_q).clamp(*target_clip(config.gamma, REWARD_RANGE))
        critic_loss = (critic(obs, goal, action) - target).square().mean()
        pi = actor(obs, goal)
        critic.requires_grad_(False)  # the actor's loss moves the actor only
        actor_loss = -critic(obs, goal, pi).mean() + config.action_l2 * pi.square().mean()
        critic.requires_grad_(True)
        self.critic_opt.zero_grad()
        self.actor_opt.zero_grad()
        (critic_loss + actor_loss).backward()
        self.critic_opt.step()
        self.actor_opt.step()

    def seconds(self, repeats: int) -> float:
        """Seconds per update, over ``repeats`` updates."""
        start = time.perf_counter()
        for _ in range(repeats):
            self.update()
        return (time.perf_counter() - start) / repeats


class PhysicsClock:
    """An env factory whose envs time their ``sim.step`` where it runs: with the local collector, the
    physics of every training and test step of the run, i.e. the bare physics of the very steps it took.
    (Envs built in worker processes keep their time there: ``complete`` tells.)"""

    def __init__(self, make_env):
        self.make_env, self.seconds, self.steps = make_env, 0.0, 0

    def __call__(self):
        env = self.make_env()
        step = env.sim.step

        def timed_step(*args):
            start = time.perf_counter()
            step(*args)
            self.seconds += time.perf_counter() - start
            self.steps += 1

        env.sim.step = timed_step
        return env

    def complete(self, steps: int) -> bool:
        return self.steps == steps


class BarePhysics:
    """One env step's physics (servo targets and substeps, ``sim.step``), no task logic: the env is stepped
    with uniformly random actions (half the episodes from a grasping start, as in training) and only its
    ``sim.step`` calls are timed."""

    def __init__(self):
        self.clock = PhysicsClock(LeverPyBulletEnv)
        self.env = self.clock()
        self.rng = np.random.default_rng(0)
        self.episodes = 0

    def seconds(self, steps: int) -> float:
        """Seconds per step, over ``steps`` steps."""
        before = self.clock.seconds
        for i in range(steps):
            if i % self.env.horizon == 0:
                self.episodes += 1
                start = "grasp" if self.episodes % 2 else "home"
                self.env.reset(seed=self.episodes, options={"start": start})
            self.env.step(self.rng.uniform(-1, 1, 4).astype(np.float32))
        return (self.clock.seconds - before) / steps

    def close(self) -> None:
        self.env.close()


class Floor:
    """An ``on_epoch`` callback that times one bare cycle after each epoch: bare physics for a cycle's env
    steps, then a cycle's bare updates, so that the bare updates follow physics as the training loop's do,
    and drift in the machine's speed over the run hits the floor as it hits the run (its time is not
    counted in the wall time). The floor is the run's updates at the median bare update, plus the run's own
    physics time where a ``PhysicsClock`` saw all of it, else its steps at the median bare physics step."""

    def __init__(self, config: AgentConfig):
        self.config = config
        self.update, self.physics = BareUpdate(config), BarePhysics()
        self.update_s: list[float] = []
        self.physics_s: list[float] = []
        self.seconds = 0.0

    def __call__(self, metrics, agent) -> None:
        start = time.perf_counter()
        torch.set_num_threads(self.config.torch_threads)
        self.physics_s.append(self.physics.seconds(self.config.episodes_per_cycle * agent.horizon))
        self.update_s.append(self.update.seconds(self.config.updates_per_cycle))
        self.seconds += time.perf_counter() - start

    def physics_total(self, steps: int, clock: PhysicsClock) -> float:
        """The floor's physics: the run's own where ``clock`` saw all ``steps``, else the bare cycles'."""
        return clock.seconds if clock.complete(steps) else steps * float(np.median(self.physics_s))

    def total(self, updates: int, steps: int, clock: PhysicsClock) -> float:
        return updates * float(np.median(self.update_s)) + self.physics_total(steps, clock)

    def close(self) -> None:
        self.physics.close()


def chained(*callbacks):
    """One ``on_epoch`` callback calling each of ``callbacks`` in turn."""

    def on_epoch(metrics, agent) -> None:
        for callback in callbacks:
            callback(metrics, agent)

    return on_epoch


def held_out_summary(make_env, agent, seed: int, episodes: int) -> dict:
    """The agent's deterministic policy on the seed's held-out episodes."""
    with contextlib.closing(make_env()) as env:
        return summary(run_episodes(env, agent.state_policy(), held_out_seeds(seed, episodes)))


class HeldOutCurve:
    """An ``on_epoch`` callback: held-out success every ``every`` epochs, and the seconds that took."""

    def __init__(self, make_env, seed: int, episodes: int, every: int):
        self.make_env, self.seed, self.episodes, self.every = make_env, seed, episodes, every
        self.success: dict[int, float] = {}
        self.seconds = 0.0

    def __call__(self, metrics, agent) -> None:
        if self.every and metrics.epoch % self.every == 0:
            start = time.perf_counter()
            self.success[metrics.epoch] = held_out_summary(self.make_env, agent, self.seed, self.episodes)[
                "success_rate"
            ]
            self.seconds += time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=positive, default=3)
    parser.add_argument("--first-seed", type=int, default=0, help="seeds are first-seed, first-seed + 1, ...")
    parser.add_argument("--epochs", type=positive, default=AgentConfig.epochs)
    parser.add_argument("--eval-episodes", type=positive, default=100)
    parser.add_argument("--algorithm", choices=("ddpg", "td3"), default=AgentConfig.algorithm)
    parser.add_argument("--collector", choices=COLLECTOR_BACKENDS, default=CollectorConfig.backend)
    parser.add_argument("--workers", type=int, default=CollectorConfig.workers, help="collector workers")
    parser.add_argument("--torch-threads", type=positive, default=AgentConfig.torch_threads)
    parser.add_argument(
        "--fixed-threads",
        action="store_true",
        help="always --torch-threads (default: fewer while other processes use the cores)",
    )
    parser.add_argument("--held-out-every", type=int, default=0, help="epochs (0: only after the last)")
    parser.add_argument(
        "--save",
        type=Path,
        default=Path("benchmarks/.cache/transfer"),
        help="where each seed's trained agent is saved (benchmarks/transfer.py fine-tunes from there)",
    )
    args = parser.parse_args()
    try:
        collection = CollectorConfig(workers=args.workers, backend=args.collector)
    except ValueError as error:
        parser.error(str(error))

    runs = []
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        config = AgentConfig(
            seed=seed,
            epochs=args.epochs,
            algorithm=args.algorithm,
            torch_threads=args.torch_threads,
            adapt_threads=not args.fixed_threads,
        )
        task = TaskConfig()
        make_env = functools.partial(LeverPyBulletEnv, task)
        clock = PhysicsClock(make_env)  # the training's envs; held-out episodes are not timed
        curve = HeldOutCurve(make_env, seed, args.eval_episodes, args.held_out_every)
        floor = Floor(config)

        start = time.perf_counter()
        result = train(clock, config, collection=collection, on_epoch=chained(curve, floor), progress=True)
        wall = time.perf_counter() - start - curve.seconds - floor.seconds
        floor.close()
        steps = result.agent.env_steps + args.epochs * config.test_episodes * result.agent.horizon
        floor_s = floor.total(result.agent.updates, steps, clock)
        timed = clock.complete(steps)
        physics_ms = floor.physics_total(steps, clock) / steps * 1000
        args.save.mkdir(parents=True, exist_ok=True)
        # with its replay: a fine-tune can draw on the pretraining's episodes (upstream_replay_share)
        save_checkpoint(
            result.agent, args.save / pretrained_file(seed, args.epochs, args.algorithm), include_replay=True
        )
        held_out = held_out_summary(make_env, result.agent, seed, args.eval_episodes)
        history = result.history
        runs.append(
            {
                "seed": seed,
                "success_per_epoch": [m.success_rate for m in history],
                "held_out_success_per_epoch": curve.success,
                "held_out_success": held_out["success_rate"],
                "held_out_success_ci95": [
                    round(held_out["success_rate_ci95_low"], 3),
                    round(held_out["success_rate_ci95_high"], 3),
                ],
                "held_out_success_home": held_out["success_rate_home"],
                "held_out_success_grasp": held_out["success_rate_grasp"],
                "held_out_reached": held_out["reached_rate"],
                "held_out_near_miss": held_out["near_miss_rate"],
                "held_out_final_error_median": round(held_out["final_error_median"], 4),
                "wall_s": round(wall, 1),
                # the updates' torch threads, mean over cycles (fewer while others use the cores)
                "torch_threads_used": round(float(np.mean([m.torch_threads for m in result.history])), 2),
                "floor_s": round(floor_s, 1),
                "wall_over_floor": round(wall / floor_s, 3),
                "bare_update_ms": round(float(np.median(floor.update_s)) * 1000, 2),
                "physics_ms_per_step": round(physics_ms, 3),
                "physics_timed_in_the_loop": timed,
                "bare_physics_ms_per_step": round(float(np.median(floor.physics_s)) * 1000, 3),
                "steps_with_tests": steps,
                "env_steps": result.agent.env_steps,
                "updates": result.agent.updates,
                "env_steps_per_s": round(float(np.mean([m.env_steps_per_s for m in history])), 1),
                "updates_per_s": round(float(np.mean([m.updates_per_s for m in history])), 1),
                "q_mean_per_epoch": [round(m.q_mean, 3) for m in history],
                "critic_loss_per_epoch": [round(m.critic_loss, 5) for m in history],
            }
        )
        print(
            f"seed {seed}: held-out success {held_out['success_rate']:.2f} (95 % interval "
            f"{held_out['success_rate_ci95_low']:.2f}-{held_out['success_rate_ci95_high']:.2f}), "
            f"{wall:.0f} s ({wall / floor_s:.2f} x floor)",
            flush=True,
        )

    median_wall = float(np.median([r["wall_s"] for r in runs]))
    median_ratio = float(np.median([r["wall_over_floor"] for r in runs]))

    header = (
        f"{'seed':>4} {'held-out':>9} {'home':>5} {'grasp':>5} {'reached':>7} {'near':>5} {'wall s':>7} "
        f"{'floor s':>7} {'x floor':>7} {'steps/s':>8} {'updates/s':>9}"
    )
    print(f"\n{header}  success per epoch (every 5th)")
    for r in runs:
        tests = " ".join(f"{s:.1f}" for s in r["success_per_epoch"][4::5])
        print(
            f"{r['seed']:>4} {r['held_out_success']:>9.2f} {r['held_out_success_home']:>5.2f} "
            f"{r['held_out_success_grasp']:>5.2f} {r['held_out_reached']:>7.2f} "
            f"{r['held_out_near_miss']:>5.2f} {r['wall_s']:>7.0f} {r['floor_s']:>7.0f} "
            f"{r['wall_over_floor']:>7.2f} {r['env_steps_per_s']:>8.0f} "
            f"{r['updates_per_s']:>9.1f}  {tests}"
        )
    for r in runs:
        if r["held_out_success_per_epoch"]:
            held_out = " ".join(f"{e}:{s:.2f}" for e, s in r["held_out_success_per_epoch"].items())
            print(f"seed {r['seed']} held-out success at epoch  {held_out}")
    for r in runs:
        print(
            f"seed {r['seed']} floor ({args.torch_threads} torch threads): bare update "
            f"{r['bare_update_ms']:.2f} ms x {r['updates']} + "
            f"{'its own' if r['physics_timed_in_the_loop'] else 'bare'} physics "
            f"{r['physics_ms_per_step']:.3f} ms x {r['steps_with_tests']} steps = {r['floor_s']:.0f} s "
            f"(bare physics alone {r['bare_physics_ms_per_step']:.3f} ms)"
        )
    print(f"median wall {median_wall:.0f} s, median {median_ratio:.2f} x floor")
    report = {
        "benchmark": "train_pybullet",
        "epochs": args.epochs,
        "algorithm": args.algorithm,
        "collector": args.collector,
        "workers": args.workers,
        "torch_threads": args.torch_threads,
        "median_held_out_success": float(np.median([r["held_out_success"] for r in runs])),
        "median_wall_s": median_wall,
        "median_wall_over_floor": median_ratio,
        "targets": {"median_held_out_success": 0.95, "wall_s": 600, "median_wall_over_floor": 1.15},
        "runs": runs,
    }
    print(json.dumps(report))


if __name__ == "__main__":
    main()
