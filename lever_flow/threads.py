"""The CPU threads torch computes with: how a waiting thread waits, and how many a stage uses.

Torch's parallel regions run on OpenMP threads. By default a thread that has finished its share of a region
spins before it sleeps. On a machine whose cores another process also uses, the region's other thread waits
for a core that is busy, and a training beside one busy process on 2 cores ran ~3x slower than alone
(``benchmarks/contention.py``; docs/benchmarks.md). With OpenMP's passive wait policy a waiting thread
sleeps at once and gives its core away. OpenMP reads the policy once, when torch loads, so
``lever_flow/__init__.py`` sets it before any of lever-flow's modules imports torch.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager

WAIT_POLICY_ENV = "OMP_WAIT_POLICY"
WAIT_POLICY = "PASSIVE"


_policy = "unknown: torch loaded before lever-flow"  # the wait policy torch loaded with


def wait_passively() -> None:
    """OpenMP's passive wait policy for this process and the processes it starts (Ray's workers, the
    emulator), unless the environment names a policy, or torch is loaded already (then it is too late)."""
    global _policy
    if "torch" not in sys.modules:
        os.environ.setdefault(WAIT_POLICY_ENV, WAIT_POLICY)
        _policy = os.environ[WAIT_POLICY_ENV].upper()


def wait_policy() -> str:
    """The wait policy torch's threads use (PASSIVE unless the environment said otherwise)."""
    return _policy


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
