"""Training takes as many torch threads as the cores other processes leave free."""

import os
import subprocess
import sys
import time

import torch

from lever_flow.threads import CpuSample, FairThreads


def test_training_takes_one_thread_fewer_per_core_that_other_processes_keep_busy():
    cores = len(os.sched_getaffinity(0))
    readings = iter(
        [
            CpuSample(wall=0.0, busy=0.0, own=0.0),
            CpuSample(wall=1.0, busy=2.0, own=2.0),  # alone: only this process used the cores
            CpuSample(wall=2.0, busy=3.9, own=2.9),  # another process kept a core busy
            CpuSample(wall=3.0, busy=5.9, own=3.5),  # ...and a light one beside it (1.4 cores in all)
            CpuSample(wall=4.0, busy=7.0, own=4.5),  # a shell's blip (0.1 core) does not count
        ]
    )
    before = torch.get_num_threads()
    try:
        fair = FairThreads(most=cores, sample=lambda: next(readings))
        assert [fair.adjust() for _ in range(4)] == [
            cores,
            max(1, cores - 1),
            max(1, cores - 2),
            cores,
        ]
    finally:
        torch.set_num_threads(before)


def test_beside_a_busy_process_training_gives_it_a_core():
    cores = len(os.sched_getaffinity(0))
    before = torch.get_num_threads()
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        fair = FairThreads(most=cores)
        time.sleep(1.0)  # the busy process takes a core meanwhile; this one sleeps
        assert fair.adjust() == max(1, cores - 1)
    finally:
        busy.kill()
        busy.wait()
        torch.set_num_threads(before)
