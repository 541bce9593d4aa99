"""lever-flow: the workflow engine, agent, tracking, explanation and visualisation (built up per issue)."""

__version__ = "0.1.0"
