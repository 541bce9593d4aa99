"""lever-flow: the workflow engine, agent, tracking, explanation and visualisation of the lever study."""

__version__ = "0.1.0"
