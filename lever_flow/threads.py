"""The CPU threads torch computes with: set for a stage, and during training as many as the cores that other
processes leave free.

A parallel region of torch ends when its last thread ends. Beside another busy process on 2 cores, one of
two threads is often descheduled, and the other waits for it: a training with two threads ran 3-4x slower
than alone, while one thread kept its pace but was up to 1.4x slower alone (``benchmarks/contention.py``, in
docs/benchmarks.md). No fixed setting is both; OpenMP's wait policies and spin counts were measured too.
So the training loop asks ``FairThreads`` before each cycle's updates, which counts the CPU time that other
processes used since it last asked. The number of threads does not change what is computed (a seeded
training learns the same weights with one or two), so a seeded run still repeats exactly.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import NamedTuple

import psutil

# other processes' use of the cores, in cores, that takes one from training: a steady fraction of a core (a
# real-time emulator) counts, since a thread that waits on it costs more than it gains; a blip does not
OTHERS_TAKE_A_CORE = 0.25


class CpuSample(NamedTuple):
    wall: float  # s, monotonic
    busy: float  # CPU s that every process on the machine has used
    own: float  # CPU s that this process has used


def cpu_sample() -> CpuSample:
    machine, own = psutil.cpu_times(), psutil.Process().cpu_times()
    busy = machine.user + machine.nice + machine.system  # guest time is counted in user already
    busy += sum(getattr(machine, name, 0.0) for name in ("irq", "softirq", "steal"))
    return CpuSample(time.monotonic(), busy, own.user + own.system)


class FairThreads:
    """Torch threads for the next stretch of work: at most ``most``, and one fewer per core that other
    processes kept busy since the last call (at least one)."""

    def __init__(self, most: int, sample: Callable[[], CpuSample] = cpu_sample):
        self.most = most
        self.cores = len(os.sched_getaffinity(0))
        self.sample = sample
        self.last = sample()

    def adjust(self) -> int:
        """Set torch's threads from what other processes used since the last call; the number set."""
        import torch  # here, as below: the engine imports this module, and refuses bad input before torch

        now = self.sample()
        wall = now.wall - self.last.wall
        if wall > 0:
            others = max(0.0, (now.busy - self.last.busy) - (now.own - self.last.own)) / wall
            taken = max(0, math.ceil(others - OTHERS_TAKE_A_CORE))
            torch.set_num_threads(max(1, min(self.most, self.cores - taken)))
        self.last = now
        return torch.get_num_threads()


@contextmanager
def torch_threads(count: int | None) -> Iterator[int]:
    """Run the block with ``count`` torch threads (None: as many as now), then restore the number before;
    yields the number the block runs with."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(count or before)
    try:
        yield torch.get_num_threads()
    finally:
        torch.set_num_threads(before)
