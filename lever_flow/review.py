"""What a stage logs about the episodes it reviews (evaluation or deployment), into the active MLflow run.

Under ``<artifact_dir>/``: ``episode_<i>.npz`` (the ``EpisodeRecord``, which the explain stage reads),
``steps.csv`` (every step of every episode) and ``episodes.json`` (initial conditions and results).
"""

from __future__ import annotations

import csv
import json
import tempfile
from pathlib import Path

import mlflow

from envs.task import ACTION_NAMES, STATE_NAMES
from lever_flow.episodes import EpisodeRecord, summary

# where stages log their reviewed episodes: a train stage's evaluation, a deploy stage's episodes
TEST_EPISODES_DIR = "test_episodes"
DEPLOY_EPISODES_DIR = "episodes"
RERUN_APP_ID = "lever-flow"
STEP_TIMELINE = "step"  # the Rerun timeline every per-step value is logged on


def episode_file(index: int) -> str:
    return f"episode_{index}.npz"


def recording_id(run_id: str, artifact_dir: str, index: int) -> str:
    """The Rerun recording id of an episode: recordings with the same id (the replay, its explanation)
    open as one in the viewer."""
    return f"{run_id}/{artifact_dir}/{index}"


def log_episodes(records: list[EpisodeRecord], artifact_dir: str) -> dict[str, float]:
    """Log ``records`` under ``artifact_dir`` of the active run; returns their summary metrics."""
    with tempfile.TemporaryDirectory() as workdir:
        out = Path(workdir)
        for i, record in enumerate(records):
            record.save(out / episode_file(i))
        with open(out / "steps.csv", "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(["episode", "step", "time", *STATE_NAMES, *ACTION_NAMES, "reward", "error"])
            for i, r in enumerate(records):
                for t in range(len(r.states)):
                    action = r.actions[t] if t < len(r.actions) else [""] * len(ACTION_NAMES)
                    reward = r.rewards[t] if t < len(r.rewards) else ""
                    writer.writerow([i, t, f"{r.times[t]:.4f}", *r.states[t], *action, reward, r.errors[t]])
        table = [
            {
                "episode": i,
                **r.initial_conditions,
                "final_error": r.final_error,
                "success": r.success,
                "options": r.options,
            }
            for i, r in enumerate(records)
        ]
        metrics = summary(records)
        (out / "episodes.json").write_text(json.dumps({"summary": metrics, "episodes": table}, indent=2))
        mlflow.log_artifacts(workdir, artifact_path=artifact_dir)
    return metrics


def load_episodes(run_id: str, artifact_dir: str) -> list[EpisodeRecord]:
    """The episode records a run logged under ``artifact_dir``, in episode order."""
    client = mlflow.MlflowClient()
    names = sorted(
        (a.path for a in client.list_artifacts(run_id, artifact_dir) if a.path.endswith(".npz")),
        key=lambda p: int(Path(p).stem.split("_")[-1]),
    )
    with tempfile.TemporaryDirectory() as workdir:
        return [
            EpisodeRecord.load(
                mlflow.artifacts.download_artifacts(run_id=run_id, artifact_path=n, dst_path=workdir)
            )
            for n in names
        ]
