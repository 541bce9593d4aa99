"""DDPG + HER in PyBullet on the paper's budget (50 epochs x 30 episodes), against its floor.

    python benchmarks/train_pybullet.py [--seeds 3] [--first-seed 0] [--epochs 50] [--eval-episodes 100]
                                        [--algorithm td3] [--collector background --torch-threads 1]
                                        [--held-out-every 10]

For each seed: success rate per epoch (10 deterministic test episodes), wall time, env steps/s and
updates/s, then success on 100 held-out seeded episodes (half from a grasping start, as in training).
In the same run it measures the floor: a bare PyTorch update of the same networks on a batch of the same
size (no TorchRL, no replay), and the bare physics of the same number of env steps (``sim.step``). Targets
(issue #4): median held-out success >= 0.95, the budget in <= 10 minutes, wall time <= 1.15 x the floor.
Prints a table and a final JSON line. ``--held-out-every N`` also scores the held-out episodes every N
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
from transfer import pretrained_file

from envs.pybullet_sim import LeverPyBulletEnv
from envs.task import TaskConfig
from lever_flow.agent.config import COLLECTOR_BACKENDS, AgentConfig, CollectorConfig
from lever_flow.agent.networks import Actor, Critic
from lever_flow.agent.train import adam, held_out_seeds, train
from lever_flow.episodes import run_episodes, summary


def bare_update_seconds(config: AgentConfig, repeats: int = 100) -> float:
    """One critic and actor update of the same networks and batch size in plain PyTorch."""
    torch.set_num_threads(config.torch_threads)
    actor, critic = Actor(19, 1, 4, config.hidden_sizes), Critic(19, 1, 4, config.hidden_sizes)
    actor_target, critic_target = copy.deepcopy(actor), copy.deepcopy(critic)
    actor_opt, critic_opt = (
        adam(actor.parameters(), config.lr_actor),
        adam(critic.parameters(), config.lr_critic),
    )
    b = config.batch_size
    obs, goal, action, reward, next_obs = (
        torch.randn(b, 19),
        torch.randn(b, 1),
        torch.rand(b, 4) * 2 - 1,
        -torch.rand(b, 1),
        torch.randn(b, 19),
    )

    def update():
        with torch.no_grad():
            target = reward + config.gamma * critic_target(next_obs, goal, actor_target(next_obs, goal))
            target = target.clamp(*config.target_clip)
        critic_loss = (critic(obs, goal, action) - target).square().mean()
        pi = actor(obs, goal)
        critic.requires_grad_(False)  # the actor's loss moves the actor only
        actor_loss = -critic(obs, goal, pi).mean() + config.action_l2 * pi.square().mean()
        critic.requires_grad_(True)
        critic_opt.zero_grad()
        actor_opt.zero_grad()
        (critic_loss + actor_loss).backward()
        critic_opt.step()
        actor_opt.step()

    for _ in range(10):
        update()
    start = time.perf_counter()
    for _ in range(repeats):
        update()
    return (time.perf_counter() - start) / repeats


def bare_physics_seconds(steps: int = 2000) -> float:
    """One env step's physics (servo targets and substeps), no task logic."""
    env = LeverPyBulletEnv()
    env.reset(seed=0, options={"start": "grasp"})
    rng = np.random.default_rng(0)
    sim = env.sim
    targets = [env.sim.state().joint_positions[:4] + 0.1 * rng.uniform(-1, 1, 4) for _ in range(steps)]
    start = time.perf_counter()
    for i, target in enumerate(targets):
        if i % 100 == 0:
            env.reset(seed=i, options={"start": "grasp" if i % 200 else "home"})
        sim.step(target, 0.019 if i % 50 < 25 else -0.01)
    elapsed = time.perf_counter() - start
    env.close()
    return elapsed / steps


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
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--first-seed", type=int, default=0, help="seeds are first-seed, first-seed + 1, ...")
    parser.add_argument("--epochs", type=int, default=AgentConfig.epochs)
    parser.add_argument("--eval-episodes", type=int, default=100)
    parser.add_argument("--algorithm", choices=("ddpg", "td3"), default=AgentConfig.algorithm)
    parser.add_argument("--collector", choices=COLLECTOR_BACKENDS, default=CollectorConfig.backend)
    parser.add_argument("--torch-threads", type=int, default=AgentConfig.torch_threads)
    parser.add_argument("--held-out-every", type=int, default=0, help="epochs (0: only after the last)")
    parser.add_argument(
        "--save",
        type=Path,
        default=Path("benchmarks/.cache/transfer"),
        help="where each seed's trained agent is saved (benchmarks/transfer.py fine-tunes from there)",
    )
    args = parser.parse_args()

    runs = []
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        config = AgentConfig(
            seed=seed, epochs=args.epochs, algorithm=args.algorithm, torch_threads=args.torch_threads
        )
        task = TaskConfig(grasp_start_probability=config.grasp_start_probability)
        make_env = functools.partial(LeverPyBulletEnv, task)
        curve = HeldOutCurve(make_env, seed, args.eval_episodes, args.held_out_every)
        start = time.perf_counter()
        collection = CollectorConfig(backend=args.collector)
        result = train(make_env, config, collection=collection, on_epoch=curve, progress=True)
        wall = time.perf_counter() - start - curve.seconds
        args.save.mkdir(parents=True, exist_ok=True)
        # with its replay: a fine-tune can draw on the pretraining's episodes (upstream_replay_share)
        result.agent.save(args.save / pretrained_file(seed, args.epochs, args.algorithm), include_replay=True)
        held_out = held_out_summary(make_env, result.agent, seed, args.eval_episodes)
        history = result.history
        runs.append(
            {
                "seed": seed,
                "success_per_epoch": [m.success_rate for m in history],
                "held_out_success_per_epoch": curve.success,
                "held_out_success": held_out["success_rate"],
                "held_out_success_home": held_out["success_rate_home"],
                "held_out_success_grasp": held_out["success_rate_grasp"],
                "held_out_final_error_median": round(held_out["final_error_median"], 4),
                "wall_s": round(wall, 1),
                "env_steps": result.agent.env_steps,
                "updates": result.agent.updates,
                "env_steps_per_s": round(float(np.mean([m.env_steps_per_s for m in history])), 1),
                "updates_per_s": round(float(np.mean([m.updates_per_s for m in history])), 1),
                "q_mean_per_epoch": [round(m.q_mean, 3) for m in history],
                "critic_loss_per_epoch": [round(m.critic_loss, 5) for m in history],
            }
        )
        print(f"seed {seed}: held-out success {held_out['success_rate']:.2f}, {wall:.0f} s", flush=True)

    config = AgentConfig(epochs=args.epochs, torch_threads=args.torch_threads)
    update_s, physics_s = bare_update_seconds(config), bare_physics_seconds()
    eval_steps = args.epochs * config.test_episodes * 100
    floor = runs[0]["updates"] * update_s + (runs[0]["env_steps"] + eval_steps) * physics_s
    median_wall = float(np.median([r["wall_s"] for r in runs]))

    header = (
        f"{'seed':>4} {'held-out':>9} {'home':>5} {'grasp':>5} {'wall s':>7} {'steps/s':>8} {'updates/s':>9}"
    )
    print(f"\n{header}  success per epoch (every 5th)")
    for r in runs:
        tests = " ".join(f"{s:.1f}" for s in r["success_per_epoch"][4::5])
        print(
            f"{r['seed']:>4} {r['held_out_success']:>9.2f} {r['held_out_success_home']:>5.2f} "
            f"{r['held_out_success_grasp']:>5.2f} {r['wall_s']:>7.0f} {r['env_steps_per_s']:>8.0f} "
            f"{r['updates_per_s']:>9.1f}  {tests}"
        )
    for r in runs:
        if r["held_out_success_per_epoch"]:
            held_out = " ".join(f"{e}:{s:.2f}" for e, s in r["held_out_success_per_epoch"].items())
            print(f"seed {r['seed']} held-out success at epoch  {held_out}")
    print(
        f"floor ({args.torch_threads} torch threads): bare update {update_s * 1000:.1f} ms "
        f"x {runs[0]['updates']} + bare physics "
        f"{physics_s * 1000:.2f} ms x {runs[0]['env_steps'] + eval_steps} steps = {floor:.0f} s; "
        f"median wall {median_wall:.0f} s = {median_wall / floor:.2f} x floor"
    )
    report = {
        "benchmark": "train_pybullet",
        "epochs": args.epochs,
        "algorithm": args.algorithm,
        "collector": args.collector,
        "torch_threads": args.torch_threads,
        "median_held_out_success": float(np.median([r["held_out_success"] for r in runs])),
        "median_wall_s": median_wall,
        "floor_s": round(floor, 1),
        "wall_over_floor": round(median_wall / floor, 3),
        "bare_update_ms": round(update_s * 1000, 2),
        "bare_physics_ms_per_step": round(physics_s * 1000, 3),
        "targets": {"median_held_out_success": 0.95, "wall_s": 600, "wall_over_floor": 1.15},
        "runs": runs,
    }
    print(json.dumps(report))


if __name__ == "__main__":
    main()
