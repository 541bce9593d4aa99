"""The names of the files in a folder of reviewed episodes (where a stage logs the folder:
``lever_flow.workflow.artefacts``): what the review writes and what a query looks for, without the review's
imports (matplotlib, pandas, Rerun), so that ``lever-flow runs`` and ``view`` start quickly."""

from __future__ import annotations

EPISODES_INDEX = "episodes.json"  # the summary, each episode's initial conditions and how it ended
RESULTS_TABLE = "results.json"  # the same per episode, as an MLflow table
RECORDINGS_DIR = "recordings"  # one Rerun recording per episode


def episode_file(index: int) -> str:
    """An episode's ``EpisodeRecord``, which the explain stage reads."""
    return f"episode_{index}.npz"


def recording_file(index: int) -> str:
    """An episode's Rerun recording, relative to its episode folder."""
    return f"{RECORDINGS_DIR}/episode_{index}.rrd"


def recording_id(run_id: str, artifact_dir: str, index: int) -> str:
    """The Rerun recording id of an episode: recordings with the same id (the replay, its explanation)
    open as one in the viewer."""
    return f"{run_id}/{artifact_dir}/{index}"
