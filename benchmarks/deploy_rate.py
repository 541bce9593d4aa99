"""The control rate a deploy achieves on the emulator, and what one step's bus traffic costs.

    python benchmarks/deploy_rate.py [--episodes 5] [--reads 500]

Starts ``lever-flow emulate``, runs the paper's test episodes (full horizon) with a policy that holds the
arm, through the same hardware back-end a real deploy uses, and reports the achieved control rate and the
step periods (target: 20 Hz, no period above 1.5 x 0.05 s); then times the sync read of all five servos
and the sync write of their goals with the official SDK. Prints a table and a final JSON line.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from envs.emulator.process import EmulatorProcess
from envs.hardware import xm430
from envs.hardware.dynamixel import DynamixelBus
from envs.hardware.robot import HardwareConfig
from envs.hardware.sim import hardware_env
from envs.task import PAPER_TEST_EPISODES, TaskConfig
from lever_flow.episodes.record import run_episode
from lever_flow.workflow.stages.deploy import control_rate

WORST_PERIOD_LIMIT = 1.5 * TaskConfig.control_period


class Still(torch.nn.Module):
    def forward(self, state):
        return torch.zeros(state.shape[0], 4)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=len(PAPER_TEST_EPISODES))
    parser.add_argument("--reads", type=int, default=500)
    args = parser.parse_args()
    with EmulatorProcess(HardwareConfig()) as emulator:
        env = hardware_env(emulator.config, TaskConfig(), emulated=True)
        try:
            start = time.perf_counter()
            records = [run_episode(env, Still(), options=o) for o in PAPER_TEST_EPISODES[: args.episodes]]
            wall = time.perf_counter() - start
        finally:
            env.close()
        rate = control_rate(records)
        periods = np.concatenate([np.diff(r.times) for r in records])
        c = emulator.config
        bus = DynamixelBus(c.dynamixel_port, c.dynamixel_baud, c.servo_ids, xm430.SERVO_NAMES)
        try:
            reads, writes = [], []
            for _ in range(args.reads):
                t = time.perf_counter()
                positions, _ = bus.read_state()
                reads.append(time.perf_counter() - t)
                t = time.perf_counter()
                bus.write_goals(positions)
                writes.append(time.perf_counter() - t)
        finally:
            bus.close()
    figures = {
        "episodes": len(records),
        "steps": int(periods.size),
        "wall_s": round(wall, 2),
        "control_hz": round(rate["deploy/control_hz"], 3),
        "period_p50_ms": round(1000 * float(np.median(periods)), 2),
        "period_p99_ms": round(1000 * float(np.percentile(periods, 99)), 2),
        "worst_period_ms": round(1000 * rate["deploy/worst_period"], 2),
        "worst_within_limit": bool(rate["deploy/worst_period"] <= WORST_PERIOD_LIMIT),
        "sync_read_p50_ms": round(1000 * float(np.median(reads)), 3),
        "sync_read_p99_ms": round(1000 * float(np.percentile(reads, 99)), 3),
        "sync_write_p50_ms": round(1000 * float(np.median(writes)), 3),
    }
    width = max(map(len, figures))
    for name, value in figures.items():
        print(f"{name:<{width}}  {value}")
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
