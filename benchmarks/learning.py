"""How fast DDPG + HER learns the lever in PyBullet: named variants of the agent, over seeds, on the same
held-out episodes, at equal episodes and at equal wall time.

    python benchmarks/learning.py [--variants paper,updates80] [--seeds 3] [--first-seed 0]
                                  [--held-out-every 5] [--eval-episodes 100] [--plot FILE] [--cache DIR]

Each run trains one variant from scratch on one seed, as a workflow's pretrain stage does (PyBullet, the
paper's task with half the training episodes grasping), scores the held-out episodes every
``--held-out-every`` epochs and after the last (100 episodes whose seeds depend on the agent's seed only, so
every variant of a seed meets the same ones), and measures its floor in the same run (``train_pybullet.py``'s:
the bare updates and the bare physics of the very steps it took). The evaluations and the floor's timings are
not counted in the wall time.

One table of variant x seed: held-out success with its 95 % interval (Wilson), split by start (home: reach,
grasp, then move; grasp: start holding the handle), the training episodes it took to reach 0.9 and 0.95
held-out (first held-out point at or above; '-' if never), wall time, floor and their ratio, and the paper's
five test episodes in PyBullet as a train stage runs them (solved, and the largest final error); then a line
per variant (medians), the floor lines, the learning curves saved as a PNG (against episodes and against
wall time) and a final JSON line.

A run is saved in ``--cache`` (default ``benchmarks/.cache/learning``) under its variant, seed and a hash of
the code and of the variant's settings, so the table can be assembled from runs made one at a time (the
machine has two cores: one training at a time) and a re-run of the same code trains only what is missing.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from train_pybullet import Floor, PhysicsClock, chained, held_out_summary
from transfer import code_fingerprint, positive

from envs.pybullet_sim import LeverPyBulletEnv
from envs.task import PAPER_TEST_EPISODES, TaskConfig
from lever_flow.agent.agent import make_agent
from lever_flow.agent.checkpoint import save_checkpoint
from lever_flow.agent.config import AgentConfig, DemonstrationConfig
from lever_flow.agent.loop import demonstration_seeds, train
from lever_flow.episodes.demonstrations import record
from lever_flow.episodes.record import run_episode

THRESHOLDS = (0.9, 0.95)


@dataclass(frozen=True)
class Variant:
    """A named way to train: what it changes in ``AgentConfig`` and in the training episodes' ``TaskConfig``
    (every other value is the paper's; the held-out episodes are the paper's task whatever the variant)."""

    description: str
    agent: dict = field(default_factory=dict)
    task: dict = field(default_factory=dict)

    def config(self, seed: int, torch_threads: int = AgentConfig.torch_threads) -> AgentConfig:
        agent = dict(self.agent)
        if "demonstrations" in agent:
            agent["demonstrations"] = DemonstrationConfig(**agent["demonstrations"])
        return AgentConfig(**{**agent, "seed": seed, "torch_threads": torch_threads})

    @property
    def demonstrated(self) -> bool:
        """Whether it learns from the oracle's demonstrations (recorded first, their time counted)."""
        return "demonstrations" in self.agent


VARIANTS = {
    "paper": Variant("the paper's table; 50 epochs x 30 episodes, 2 a cycle, 40 updates a cycle"),
    "updates80": Variant(
        "80 updates a cycle (the reference code's n_batches doubled)", {"updates_per_cycle": 80}
    ),
    "updates20": Variant("20 updates a cycle (n_batches halved)", {"updates_per_cycle": 20}),
    "batch512": Variant("mini-batches of 512", {"batch_size": 512}),
    "cycles30": Variant(
        "'30 training episodes per epoch' read as 30 cycles of 2: 3000 episodes", {"episodes_per_epoch": 60}
    ),
    "cycles30_updates20": Variant(
        "30 cycles of 2 an epoch (3000 episodes) at 20 updates a cycle: the paper's updates, twice the data",
        {"episodes_per_epoch": 60, "updates_per_cycle": 20},
    ),
    "demos": Variant(
        "300 episodes (10 x 30), learning from 100 oracle demonstrations: a quarter of every batch, "
        "Q-filtered behaviour cloning (weight 1)",
        {"epochs": 10, "demonstrations": {"episodes": 100}},
    ),
    "demos_bc10": Variant(
        "demos, behaviour cloning weighted 10", {"epochs": 10, "demonstrations": {"bc_weight": 10.0}}
    ),
    "demos_share50_bc10": Variant(
        "demos, half of every batch from them, cloning weighted 10",
        {"epochs": 10, "demonstrations": {"batch_share": 0.5, "bc_weight": 10.0}},
    ),
    "demos_bc100": Variant(
        "demos, behaviour cloning weighted 100", {"epochs": 10, "demonstrations": {"bc_weight": 100.0}}
    ),
    "demos1000_share50": Variant(
        "demos with 1,000 oracle demonstrations, half of every batch from them",
        {"epochs": 10, "demonstrations": {"episodes": 1000, "batch_share": 0.5}},
    ),
    "demos1000_share50_gripper_free": Variant(
        "demos1000_share50 without the action penalty on the gripper's command (the oracle's is +-1; the "
        "penalty pulls it to 0, its open/close switch)",
        {"epochs": 10, "gripper_action_l2": 0.0, "demonstrations": {"episodes": 1000, "batch_share": 0.5}},
    ),
    "demos1000_share50_unpenalised": Variant(
        "demos1000_share50 without the action penalty (the paper's lambda = 1 holds the actions near 0, "
        "still at home, where the critic's gradient is flat)",
        {
            "epochs": 10,
            "action_l2": 0.0,
            "gripper_action_l2": 0.0,
            "demonstrations": {"episodes": 1000, "batch_share": 0.5},
        },
    ),
    "demos1000_share50_nstep10": Variant(
        "demos1000_share50 with 10-step returns (a home start's reward lies 40-60 steps on; one-step targets "
        "moving 5 % a cycle carry it back ~8 steps in 300 episodes)",
        {"epochs": 10, "n_step": 10, "demonstrations": {"episodes": 1000, "batch_share": 0.5}},
    ),
    "demos1000_share50_unfiltered": Variant(
        "demos1000_share50 cloning every demonstration row (no Q-filter: on home states the critic rated "
        "the actor's own actions above the oracle's on ~75 % of the rows, vetoing the cloning there)",
        {"epochs": 10, "demonstrations": {"episodes": 1000, "batch_share": 0.5, "q_filter": False}},
    ),
    "demos_updates80_bc10": Variant(
        "demos, cloning weighted 10, 80 updates a cycle",
        {"epochs": 10, "updates_per_cycle": 80, "demonstrations": {"bc_weight": 10.0}},
    ),
    "cycles30_wide": Variant(
        "cycles30_updates20, the training episodes' lever 0.17-0.27 m away (the test episodes lie at 0.18 "
        "and 0.26, the ends of the task's range)",
        {"episodes_per_epoch": 60, "updates_per_cycle": 20},
        task={"lever_distance": (0.17, 0.27)},
    ),
    "gripper_free": Variant(
        "cycles30_updates20, no action penalty on the gripper command (its sign opens or closes; the "
        "penalty holds it near 0)",
        {"episodes_per_epoch": 60, "updates_per_cycle": 20, "gripper_action_l2": 0.0},
    ),
    "reach": Variant(
        "a quarter of the training episodes start reaching (open gripper 1-8 cm behind the handle), a "
        "quarter at home, half grasping",
        task={"reach_start_probability": 0.25},
    ),
}


def run_key(name: str, seed: int, args) -> str:
    """The cache file of one run: its variant, seed and evaluation settings. (The code that made it is in
    the file, ``code``, and shown beside the table: delete the cache after a change that alters learning.)"""
    variant = VARIANTS[name]
    settings = [variant.agent, args.held_out_every, args.eval_episodes, args.torch_threads]
    settings = json.dumps(settings + ([variant.task] if variant.task else []), sort_keys=True)
    return f"{name}_seed{seed}_{hashlib.sha256(settings.encode()).hexdigest()[:8]}.json"


class Curve:
    """An ``on_epoch`` callback: the held-out summary every ``every`` epochs, with the training episodes and
    the wall time (less this callback's and ``floor``'s own time) it took to get there."""

    def __init__(self, make_env, seed: int, episodes: int, every: int, floor: Floor, spent: float = 0.0):
        self.make_env, self.seed, self.episodes, self.every, self.floor = (
            make_env,
            seed,
            episodes,
            every,
            floor,
        )
        self.points: list[dict] = []
        self.seconds = 0.0
        self.start = time.perf_counter() - spent  # e.g. recording the demonstrations

    def wall(self) -> float:
        return time.perf_counter() - self.start - self.seconds - self.floor.seconds

    def __call__(self, metrics, agent) -> None:
        if self.every and metrics.epoch % self.every == 0:
            self.add(agent)

    def add(self, agent) -> dict:
        wall = self.wall()
        start = time.perf_counter()
        held_out = held_out_summary(self.make_env, agent, self.seed, self.episodes)
        self.seconds += time.perf_counter() - start
        point = {"epoch": agent.epoch, "episodes": agent.episodes, "wall_s": round(wall, 1), **held_out}
        if not self.points or self.points[-1]["epoch"] != agent.epoch:
            self.points.append(point)
        return point


def train_run(name: str, seed: int, args, save: Path) -> dict:
    """Train ``name`` on ``seed`` and save the agent to ``save``; its held-out curve, final summary, wall
    time and floor."""
    variant = VARIANTS[name]
    config = variant.config(seed, args.torch_threads)
    paper_task = TaskConfig()
    task = dataclasses.replace(paper_task, **variant.task)
    clock = PhysicsClock(functools.partial(LeverPyBulletEnv, task))  # training's envs: their physics timed
    evaluation_env = functools.partial(LeverPyBulletEnv, paper_task)
    demonstrations = None
    if variant.demonstrated:  # as a demonstrate stage records them; their time is the run's
        demonstrations = record(
            functools.partial(LeverPyBulletEnv, task),
            demonstration_seeds(seed, config.demonstrations.episodes),
        )
    floor = Floor(config)
    spent = demonstrations.seconds if demonstrations is not None else 0.0
    curve = Curve(evaluation_env, seed, args.eval_episodes, args.held_out_every, floor, spent)
    with contextlib.closing(LeverPyBulletEnv(task)) as env:  # tells the agent its sizes
        agent = make_agent(env, config, demonstrations.episodes if demonstrations is not None else None)
    result = train(clock, config, agent=agent, on_epoch=chained(curve, floor), progress=True)
    final = curve.add(result.agent)
    test = paper_test(evaluation_env, result.agent)
    wall = curve.points[-1]["wall_s"]
    floor.close()
    agent = result.agent
    steps = agent.env_steps + config.epochs * config.test_episodes * agent.horizon
    floor_s = floor.total(agent.updates, steps, clock)
    save.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(
        agent, save, include_replay=True
    )  # with its replay: a fine-tune can draw on it (transfer.py)
    return {
        "variant": name,
        "seed": seed,
        "agent": dataclasses.asdict(config),
        "task": variant.task,
        "episodes": agent.episodes,
        "updates": agent.updates,
        "held_out": {k: final[k] for k in final if k not in ("epoch", "episodes", "wall_s")},
        "test_final_errors": test,
        "curve": [{k: p[k] for k in ("epoch", "episodes", "wall_s", "success_rate")} for p in curve.points],
        "wall_s": wall,
        "floor_s": round(floor_s, 1),
        "wall_over_floor": round(wall / floor_s, 3),
        "bare_update_ms": round(float(np.median(floor.update_s)) * 1000, 2),
        "physics_ms_per_step": round(floor.physics_total(steps, clock) / steps * 1000, 3),
        "steps_with_tests": steps,
        "torch_threads": config.torch_threads,
        "demonstration_s": round(spent, 1),
        "demonstration_success": demonstrations.success_rate if demonstrations is not None else None,
        "code": code_fingerprint(),
    }


def paper_test(make_env, agent) -> list[float]:
    """Final |angle - goal| of the paper's five test episodes, run as a train stage runs them."""
    with contextlib.closing(make_env()) as env:
        policy = agent.state_policy()
        return [
            round(run_episode(env, policy, seed=i, options=o).final_error, 4)
            for i, o in enumerate(PAPER_TEST_EPISODES)
        ]


def episodes_to(curve: list[dict], threshold: float) -> int | None:
    """Training episodes at the first held-out point at or above ``threshold``."""
    return next((p["episodes"] for p in curve if p["success_rate"] >= threshold), None)


def plot(runs: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, 2, figsize=(12, 4.5), sharey=True)
    names = list(dict.fromkeys(r["variant"] for r in runs))
    colours = {name: f"C{i}" for i, name in enumerate(names)}
    for r in runs:
        curve = r["curve"]
        label = (
            r["variant"]
            if r["seed"] == min(x["seed"] for x in runs if x["variant"] == r["variant"])
            else None
        )
        for axis, key in zip(axes, ("episodes", "wall_s")):
            axis.plot(
                [p[key] for p in curve],
                [p["success_rate"] for p in curve],
                color=colours[r["variant"]],
                marker=".",
                label=label,
                alpha=0.8,
            )
    for axis, label in zip(axes, ("training episodes", "wall time, s (evaluations not counted)")):
        axis.axhline(0.95, color="grey", linestyle="--", linewidth=0.8)
        axis.set_xlabel(label)
        axis.grid(alpha=0.3)
    axes[0].set_ylabel("held-out success (100 episodes)")
    axes[0].legend(loc="lower right")
    figure.suptitle("DDPG + HER on the lever in PyBullet: one line per seed")
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)


def variant_list(text: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in VARIANTS]
    if unknown or not names:
        raise argparse.ArgumentTypeError(
            f"unknown variant {unknown[0] if unknown else text!r}; expected some of {', '.join(VARIANTS)}"
        )
    return names


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", type=variant_list, default=["paper"], help=", ".join(VARIANTS))
    parser.add_argument("--seeds", type=positive, default=3)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--held-out-every", type=int, default=5, help="epochs between held-out scores")
    parser.add_argument("--eval-episodes", type=positive, default=100)
    parser.add_argument(
        "--torch-threads",
        type=positive,
        default=AgentConfig.torch_threads,
        help="per run; with 1, two runs (--first-seed) can share a 2-core machine without slowing each other",
    )
    parser.add_argument("--plot", type=Path, default=Path("benchmarks/.cache/learning/curves.png"))
    parser.add_argument("--cache", type=Path, default=Path("benchmarks/.cache/learning"))
    parser.add_argument("--cached-only", action="store_true", help="print the table of runs already made")
    args = parser.parse_args()

    runs = []
    for name in args.variants:
        for seed in range(args.first_seed, args.first_seed + args.seeds):
            path = args.cache / run_key(name, seed, args)
            if path.is_file():
                runs.append(json.loads(path.read_text()))
                continue
            if args.cached_only:
                continue
            print(f"{name} seed {seed}: {VARIANTS[name].description}", flush=True)
            run = train_run(name, seed, args, path.with_suffix(".pt"))
            path.write_text(json.dumps(run))
            runs.append(run)
            h = run["held_out"]
            print(
                f"{name} seed {seed}: held-out {h['success_rate']:.2f} in {run['wall_s']:.0f} s", flush=True
            )
    if not runs:
        parser.error("no runs")
    report(runs, args)


def at_wall(curve: list[dict], seconds: float) -> float | None:
    """Held-out success at the last curve point reached within ``seconds`` of wall time."""
    reached = [p["success_rate"] for p in curve if p["wall_s"] <= seconds * 1.02]  # 2 %: timing noise
    return reached[-1] if reached else None


def test_cells(run: dict) -> str:
    """The paper's five test episodes solved, and the largest final error among them (rad)."""
    errors = run.get("test_final_errors")  # runs cached before the column was added have none
    if errors is None:
        return f"{'-':>4} {'-':>6}"
    solved = sum(e < TaskConfig.success_threshold for e in errors)
    return f"{solved:>2}/{len(errors)} {max(errors):>6.3f}"


def report(runs: list[dict], args) -> None:
    # equal wall time: every run scored at the median wall time of the quickest variant in the table
    walls = {r["variant"]: [] for r in runs}
    for r in runs:
        walls[r["variant"]].append(r["wall_s"])
    equal_wall = min(float(np.median(w)) for w in walls.values())
    header = (
        f"{'variant':<20} {'seed':>4} {'episodes':>8} {'held-out':>9} {'95 % interval':>13} {'home':>5} "
        f"{'grasp':>5} {'ep->0.9':>7} {'ep->0.95':>8} {f'@{equal_wall:.0f} s':>7} {'wall s':>7} "
        f"{'floor s':>7} {'x floor':>7} {'test':>4} {'worst':>6}"
    )
    print("\n" + header)

    nan = float("nan")

    def cell(value) -> str:
        return "-" if value is None else str(value)

    for r in runs:
        h = r["held_out"]
        interval = f"{h['success_rate_ci95_low']:.2f}-{h['success_rate_ci95_high']:.2f}"
        print(
            f"{r['variant']:<20} {r['seed']:>4} {r['episodes']:>8} {h['success_rate']:>9.2f} {interval:>13} "
            f"{h.get('success_rate_home', nan):>5.2f} {h.get('success_rate_grasp', nan):>5.2f} "
            f"{cell(episodes_to(r['curve'], 0.9)):>7} {cell(episodes_to(r['curve'], 0.95)):>8} "
            f"{cell(at_wall(r['curve'], equal_wall)):>7} "
            f"{r['wall_s']:>7.0f} {r['floor_s']:>7.0f} {r['wall_over_floor']:>7.2f} {test_cells(r)}"
        )
    summaries = {}
    for name in dict.fromkeys(r["variant"] for r in runs):
        of = [r for r in runs if r["variant"] == name]
        summaries[name] = {
            "description": VARIANTS[name].description,
            "seeds": [r["seed"] for r in of],
            "median_held_out_success": float(np.median([r["held_out"]["success_rate"] for r in of])),
            "median_wall_s": float(np.median([r["wall_s"] for r in of])),
            "median_wall_over_floor": float(np.median([r["wall_over_floor"] for r in of])),
        }
        s = summaries[name]
        print(
            f"{name}: median held-out {s['median_held_out_success']:.2f} over seeds {s['seeds']}, "
            f"median wall {s['median_wall_s']:.0f} s ({s['median_wall_over_floor']:.2f} x floor): "
            f"{s['description']}"
        )
    for r in runs:
        print(
            f"{r['variant']} seed {r['seed']} floor ({r['torch_threads']} torch threads): bare update "
            f"{r['bare_update_ms']:.2f} ms x {r['updates']} + physics {r['physics_ms_per_step']:.3f} ms x "
            f"{r['steps_with_tests']} steps = {r['floor_s']:.0f} s"
        )
    codes = sorted({r["code"] for r in runs})
    print(f"code: {', '.join(codes)}" + (" (runs made by different code)" if len(codes) > 1 else ""))
    plot(runs, args.plot)
    print(f"learning curves: {args.plot}")
    print(
        f"@{equal_wall:.0f} s: held-out success at the quickest variant's median wall time (equal wall time)"
    )
    report = {"benchmark": "learning", "target_success": 0.95, "equal_wall_s": equal_wall}
    print(json.dumps({**report, "variants": summaries, "runs": runs}))


if __name__ == "__main__":
    main()
