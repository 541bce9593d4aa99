"""Collection speed per backend and worker count: env steps/s of a train stage's collector.

    python benchmarks/collect_scaling.py [--sim pybullet] [--episodes 2] [--cycles 20] [--workers 1 2]
                                         [--threads 2]

For each (backend, workers) — ``local`` in this process, ``multiprocess`` and ``ray`` with each worker
count — build the collector ``train()`` builds (``make_collector``, the paper's exploration, the cycle's
episodes split over the workers), collect one warm-up batch, then ``--cycles`` seeded batches of whole
episodes, each after a weight update as in training. Env steps/s is from the median batch time (robust to
a busy machine); start-up is the time to build the collector and its workers. Prints a table and a final
JSON line. ``--threads`` is this process's torch threads, as ``train()`` sets them (``torch_threads``);
it matters to ``local``, whose policy runs here; each worker runs on one thread.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

from envs import BACKENDS, env_class
from lever_flow.agent.agent import make_agent
from lever_flow.agent.config import AgentConfig, CollectorConfig
from lever_flow.agent.loop import make_collector


def measure(sim: str, collection: CollectorConfig, episodes: int, cycles: int) -> dict:
    make_env = env_class(sim)
    agent = make_agent(make_env(), AgentConfig(episodes_per_cycle=episodes, episodes_per_epoch=episodes))
    start = time.perf_counter()
    collector = make_collector(make_env, agent, collection)
    batches = iter(collector)
    next(batches)  # warm-up: the workers' first batch also builds their buffers
    startup = time.perf_counter() - start
    times = []
    for cycle in range(cycles):
        t = time.perf_counter()
        collector.set_seed(cycle * episodes)
        next(batches)
        times.append(time.perf_counter() - t)
    collector.shutdown()
    return {
        "backend": collection.backend,
        "workers": collection.workers,
        "env_steps_per_s": round(episodes * agent.horizon / statistics.median(times), 1),
        "startup_s": round(startup, 2),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sim", choices=sorted(BACKENDS), default="pybullet")
    parser.add_argument("--episodes", type=int, default=2, help="episodes per cycle (the paper: 2)")
    parser.add_argument("--cycles", type=int, default=20, help="timed batches per configuration")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--threads", type=int, default=AgentConfig().torch_threads)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    configs = [CollectorConfig()] + [
        CollectorConfig(w, backend) for backend in ("multiprocess", "ray") for w in args.workers
    ]
    results = [measure(args.sim, c, args.episodes, args.cycles) for c in configs]
    local = results[0]["env_steps_per_s"]
    print(f"{'backend':<13} {'workers':>7} {'env steps/s':>12} {'vs local':>9} {'start-up s':>11}")
    for r in results:
        print(
            f"{r['backend']:<13} {r['workers']:>7} {r['env_steps_per_s']:>12.1f} "
            f"{r['env_steps_per_s'] / local:>8.2f}x {r['startup_s']:>11.2f}"
        )
    print(
        json.dumps(
            {
                "benchmark": "collect_scaling",
                "sim": args.sim,
                "episodes_per_cycle": args.episodes,
                "cycles": args.cycles,
                "threads": args.threads,
                "results": results,
            }
        )
    )


if __name__ == "__main__":
    main()
