"""The CPU threads torch computes with in a stage: set for the stage, restored after it."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager


@contextmanager
def torch_threads(count: int | None) -> Iterator[int]:
    """Run the block with ``count`` torch threads (None: as many as now), then restore the number before;
    yields the number the block runs with."""
    import torch  # here: the engine, which calls it, refuses bad input before torch is loaded

    before = torch.get_num_threads()
    torch.set_num_threads(count or before)
    try:
        yield torch.get_num_threads()
    finally:
        torch.set_num_threads(before)
