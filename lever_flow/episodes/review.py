"""What a stage logs about the episodes it reviews (evaluation or deployment), into the active MLflow run.

Under ``<artifact_dir>/``: ``episode_<i>.npz`` (the ``EpisodeRecord``, which the explain stage reads),
``steps.csv`` (every step of every episode), ``episodes.json`` (summary, initial conditions and results),
``initial_conditions.csv`` (the paper's table), ``errors.png`` and ``trajectory.png`` (the paper's
figures) and ``recordings/episode_<i>.rrd`` (one Rerun recording per episode).
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import mlflow
import pandas as pd
from mlflow.data.pandas_dataset import PandasDataset

from envs.task import ACTION_NAMES, STATE_NAMES
from lever_flow import stopping
from lever_flow.episodes.files import (
    EPISODES_INDEX,
    RECORDINGS_DIR,
    RESULTS_TABLE,
    episode_file,
    recording_file,
    recording_id,
)
from lever_flow.episodes.plots import error_plot, trajectory_plot
from lever_flow.episodes.record import GOAL_ANGLE, LEVER_ANGLE, LEVER_BASE, EpisodeRecord, summary
from lever_flow.episodes.recording import record_episode


def initial_conditions_table(records: list[EpisodeRecord]) -> list[dict]:
    """The paper's table of test episodes: |theta_start - theta_goal|, the initial end-effector-to-handle
    distance, and how each episode ended."""
    return [
        {
            "episode": i,
            **r.initial_conditions,
            "lever_angle": float(r.states[0, LEVER_ANGLE]),
            "goal": float(r.states[0, GOAL_ANGLE]),
            "final_error": r.final_error,
            "success": r.success,
        }
        for i, r in enumerate(records)
    ]


def episodes_dataset(records: list[EpisodeRecord], name: str) -> PandasDataset:
    """Which episodes ``records`` are, as an MLflow dataset named ``name``: per episode (the rows, in order)
    the seed that drew it, how it started, the lever base and the start and goal angles. A seed is a number
    that may be missing (initial conditions given, not drawn): a double, NaN then, as MLflow's schemas
    declare such a column."""
    rows = [
        {
            "seed": float(r.options.get("seed", math.nan)),
            "start": r.options.get("start", ""),
            "lever_x": float(r.states[0, LEVER_BASE][0]),
            "lever_y": float(r.states[0, LEVER_BASE][1]),
            "lever_angle": float(r.states[0, LEVER_ANGLE]),
            "goal": float(r.states[0, GOAL_ANGLE]),
        }
        for r in records
    ]
    return mlflow.data.from_pandas(pd.DataFrame(rows), name=name)


def log_episodes(records: list[EpisodeRecord], artifact_dir: str) -> dict[str, float]:
    """Log ``records`` under ``artifact_dir`` of the active run; returns their summary metrics."""
    if not records:
        raise ValueError("log_episodes needs at least one episode")
    run = mlflow.active_run()
    if run is None:
        raise RuntimeError("log_episodes logs into the active MLflow run, and there is none")
    run_id = run.info.run_id
    with stopping.work_folder() as workdir:
        out = Path(workdir)
        (out / RECORDINGS_DIR).mkdir()
        for i, record in enumerate(records):
            record.save(out / episode_file(i))
            record_episode(record, out / recording_file(i), recording_id(run_id, artifact_dir, i))
        with open(out / "steps.csv", "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(["episode", "step", "time", *STATE_NAMES, *ACTION_NAMES, "reward", "error"])
            for i, r in enumerate(records):
                for t in range(len(r.states)):
                    action = r.actions[t] if t < len(r.actions) else [""] * len(ACTION_NAMES)
                    reward = r.rewards[t] if t < len(r.rewards) else ""
                    writer.writerow([i, t, f"{r.times[t]:.4f}", *r.states[t], *action, reward, r.errors[t]])
        table = initial_conditions_table(records)
        with open(out / "initial_conditions.csv", "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(table[0]))
            writer.writeheader()
            writer.writerows(table)
        episodes = [{**row, "options": r.options} for row, r in zip(table, records)]
        metrics = summary(records)
        (out / EPISODES_INDEX).write_text(json.dumps({"summary": metrics, "episodes": episodes}, indent=2))
        error_plot(records, out / "errors.png")
        trajectory_plot(records, out / "trajectory.png")
        mlflow.log_artifacts(workdir, artifact_path=artifact_dir)
    # the paper's table again, as a table the MLflow UI shows (its artefact view compares runs' tables)
    mlflow.log_table(
        {key: [row[key] for row in table] for key in table[0]}, f"{artifact_dir}/{RESULTS_TABLE}"
    )
    return metrics


def load_episodes(run_id: str, artifact_dir: str) -> list[EpisodeRecord]:
    """The episode records a run logged under ``artifact_dir``, in episode order."""
    client = mlflow.MlflowClient()
    names = sorted(
        (a.path for a in client.list_artifacts(run_id, artifact_dir) if a.path.endswith(".npz")),
        key=lambda p: int(Path(p).stem.split("_")[-1]),
    )
    with stopping.work_folder() as workdir:
        return [
            EpisodeRecord.load(
                mlflow.artifacts.download_artifacts(run_id=run_id, artifact_path=n, dst_path=workdir)
            )
            for n in names
        ]
