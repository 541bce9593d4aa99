"""lever-flow: the workflow engine, agent, tracking, explanation and visualisation (built up per issue)."""

__version__ = "0.1.0"

from lever_flow import threads

threads.wait_passively()  # before any module of lever-flow imports torch: OpenMP reads it as torch loads
