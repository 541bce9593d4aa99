"""Reviewed episodes in MLflow: the paper's table and figures, and a Rerun recording per episode that the
Rerun CLI itself verifies."""

import csv
import json
import subprocess
import sys
from pathlib import Path

import matplotlib.image
import mlflow
import numpy as np
import pytest
import rerun.chunk
import torch
from rerun.urdf import UrdfTree
from scipy.spatial.transform import Rotation

from envs.mujoco_sim import LeverMuJoCoEnv
from envs.oracle import OracleController
from envs.params import ARM, END_EFFECTOR_LINK, LEVER, LEVER_LENGTH
from envs.task import PAPER_TEST_EPISODES, handle_position
from envs.urdf import ARM_URDF, LEVER_URDF
from lever_flow.episodes.plots import gripper_changes
from lever_flow.episodes.record import run_episode
from lever_flow.episodes.recording import ARM_FRAMES, LEVER_FRAMES, WORLD_FRAME, record_episode
from lever_flow.episodes.review import episodes_dataset, log_episodes, recording_id
from lever_flow.workflow.artefacts import TEST_EPISODES_DIR

RERUN = Path(sys.executable).parent / "rerun"


class OraclePolicy(torch.nn.Module):
    """The scripted expert behind the state -> action interface policies have (one per episode)."""

    def __init__(self):
        super().__init__()
        self.oracle = OracleController()

    def forward(self, state):
        s = state[0].numpy()
        action = self.oracle({"observation": s[:19], "desired_goal": s[19:]})
        return torch.as_tensor(action, dtype=torch.float32).unsqueeze(0)


@pytest.fixture(scope="module")
def records():
    env = LeverMuJoCoEnv()
    yield [run_episode(env, OraclePolicy(), options=o) for o in PAPER_TEST_EPISODES]
    env.close()


@pytest.fixture(scope="module")
def logged(records, tmp_path_factory, new_store):
    """The five test episodes logged into a run of a temporary store, and that run's artefact folder."""
    root = tmp_path_factory.mktemp("review")
    new_store(root)
    mlflow.set_tracking_uri(f"sqlite:///{root / 'mlflow.db'}")
    experiment = mlflow.create_experiment("review", artifact_location=str(root / "mlruns"))
    with mlflow.start_run(experiment_id=experiment) as run:
        metrics = log_episodes(records, TEST_EPISODES_DIR)
    folder = mlflow.artifacts.download_artifacts(run_id=run.info.run_id, artifact_path=TEST_EPISODES_DIR)
    return run.info.run_id, Path(folder), metrics


def test_every_episode_has_a_rerun_recording_that_verifies_under_its_run(logged):
    run_id, folder, _ = logged
    files = sorted((folder / "recordings").glob("*.rrd"))
    assert [f.name for f in files] == [f"episode_{i}.rrd" for i in range(len(PAPER_TEST_EPISODES))]
    verify = subprocess.run([RERUN, "rrd", "verify", *files], capture_output=True, text=True, timeout=60)
    assert verify.returncode == 0, verify.stderr
    printed = subprocess.run(
        [RERUN, "rrd", "print", "--verbose", files[2]], capture_output=True, text=True, timeout=60
    )
    contents = printed.stdout + printed.stderr
    assert recording_id(run_id, TEST_EPISODES_DIR, 2) in contents
    for entity in (
        "/world/open_manipulator_x",
        "/tf/arm/joint2",
        "/tf/lever/lever_joint",
        "/world/goal",
        "/episode/lever/error",
    ):
        assert entity in contents, entity
    assert "/episode/action/gripper" in contents and "/episode/reward" in contents


def test_the_paper_figures_are_images(logged):
    _, folder, _ = logged
    for name in ("errors.png", "trajectory.png"):
        image = matplotlib.image.imread(folder / name)
        assert image.ndim == 3 and image.shape[0] > 200 and image.shape[1] > 200, name
        assert image[..., :3].std() > 0.05, f"{name} is blank"


def test_the_initial_conditions_table_holds_the_paper_gaps_and_the_results(logged, records):
    _, folder, metrics = logged
    with open(folder / "initial_conditions.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["episode"]) for r in rows] == list(range(5))
    gaps = [abs(o["lever_angle"] - o["goal"]) for o in PAPER_TEST_EPISODES]
    assert [float(r["start_goal_gap"]) for r in rows] == pytest.approx(gaps, abs=1e-3)
    distances = [float(r["ee_lever_distance"]) for r in rows]
    assert all(0.05 < d < 0.2 for d in distances) and max(distances) in (distances[0], distances[4])
    assert [r["success"] for r in rows] == [str(r.success) for r in records]
    episodes = json.loads((folder / "episodes.json").read_text())
    assert episodes["summary"] == metrics and metrics["success_rate"] == 1.0  # the oracle solves them
    assert [e["start_goal_gap"] for e in episodes["episodes"]] == pytest.approx(gaps, abs=1e-3)


def _recorded_frames(path: Path, step: int) -> dict[str, tuple[str, Rotation, np.ndarray]]:
    """Every transform of a recording at ``step``, read back from its file: child frame -> (parent, pose)."""
    frames = {}
    for chunk in rerun.chunk.RrdReader(path).stream().to_chunks():
        columns = chunk.to_record_batch().to_pydict()
        if "Transform3D:child_frame" not in columns:
            continue
        rows = range(len(columns["Transform3D:child_frame"]))
        if not chunk.is_static:
            rows = [columns["step"].index(step)]
        for i in rows:
            rotation = Rotation.identity()
            if columns.get("Transform3D:quaternion"):
                rotation = Rotation.from_quat(columns["Transform3D:quaternion"][i][0])
            elif columns.get("Transform3D:rotation_axis_angle"):
                axis_angle = columns["Transform3D:rotation_axis_angle"][i][0]
                rotation = Rotation.from_rotvec(np.array(axis_angle["axis"]) * axis_angle["angle"])
            translation = np.array(columns.get("Transform3D:translation", [[[0, 0, 0]]] * len(rows))[i][0])
            frames[columns["Transform3D:child_frame"][i][0]] = (
                columns["Transform3D:parent_frame"][i][0],
                rotation,
                translation,
            )
    return frames


def _in_world(frames, frame: str, point=(0.0, 0.0, 0.0)) -> np.ndarray:
    """``point`` of ``frame`` in the world, walking the recorded transforms up to the world frame."""
    point = np.asarray(point, dtype=float)
    while frame != WORLD_FRAME:
        frame, rotation, translation = frames[frame]
        point = rotation.apply(point) + translation
    return point


def test_the_recording_draws_the_urdf_links_where_the_simulator_had_them(records, tmp_path):
    for record in records[:2]:
        path = record_episode(record, tmp_path / "episode.rrd", "urdf-check")
        entities = {chunk.entity_path for chunk in rerun.chunk.RrdReader(path).stream().to_chunks()}
        for urdf, model in ((ARM_URDF, ARM), (LEVER_URDF, LEVER)):
            tree = UrdfTree.from_file_path(urdf, "world")
            for link in (link for link in model.links if link.shapes):
                drawn = tree.get_visual_geometry_paths(link.name)
                assert len(drawn) == len(link.shapes) and set(drawn) <= entities, link.name
        lever = record.states[0, 12:15]
        heading = float(record.states[0, 0])
        for t in (0, 50, len(record.states) - 1):
            frames = _recorded_frames(path, t)
            hand = _in_world(frames, ARM_FRAMES + END_EFFECTOR_LINK)
            assert np.linalg.norm(hand - record.end_effector[t]) < 1e-3
            handle = _in_world(frames, LEVER_FRAMES + "lever_link", (0, 0, LEVER_LENGTH))
            expected = handle_position(lever, heading, float(record.states[t, 18]))
            assert np.allclose(handle, expected, atol=1e-5)
        # the fingers stand apart as far as the recorded finger joints say
        frames = _recorded_frames(path, 0)
        fingers = [_in_world(frames, ARM_FRAMES + f"gripper_{side}_link") for side in ("left", "right")]
        expected = 2 * ARM.joint("gripper_left_joint").xyz[1] + record.states[0, 4] + record.states[0, 5]
        assert np.linalg.norm(fingers[0] - fingers[1]) == pytest.approx(expected, abs=1e-6)


def test_gripper_changes_are_the_oracle_closing_on_the_handle_then_letting_go(records):
    for record in records:
        changes = gripper_changes(record)
        assert changes[0][1] is False  # starts open at home: the first change closes
        assert all(a[1] != b[1] for a, b in zip(changes, changes[1:]))
        for t, opened in changes:
            assert (record.actions[t, 3] >= 0) == opened


def test_the_episodes_dataset_declares_its_columns_types_without_a_warning_and_a_missing_seed_as_nan(
    records, tmp_path, new_store
):
    import warnings

    new_store(tmp_path)
    mlflow.set_tracking_uri(f"sqlite:///{tmp_path / 'mlflow.db'}")
    dataset = episodes_dataset(records, "the paper's test episodes")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # MLflow's hint on integer columns, or any other
        with mlflow.start_run():
            mlflow.log_input(dataset, context="evaluation")
    types = {c["name"]: c["type"] for c in json.loads(dataset.to_dict()["schema"])["mlflow_colspec"]}
    assert types["seed"] == "double" and types["start"] == "string" and types["goal"] == "double"
    assert dataset.df["seed"].isna().all()  # the paper's five are given, not drawn from a seed


def test_log_episodes_refuses_without_an_active_run_or_episodes(records):
    assert mlflow.active_run() is None
    with pytest.raises(RuntimeError, match="active MLflow run"):
        log_episodes(records[:1], TEST_EPISODES_DIR)
    with pytest.raises(ValueError, match="at least one episode"):
        log_episodes([], TEST_EPISODES_DIR)


def test_a_deploy_stage_hands_on_the_index_its_review_writes():
    from lever_flow.episodes.review import EPISODES_INDEX
    from lever_flow.workflow import artefacts

    assert artefacts.DEPLOY_EPISODES == f"{artefacts.DEPLOY_EPISODES_DIR}/{EPISODES_INDEX}"


def test_finding_an_explain_runs_recordings_loads_neither_shap_nor_the_stage_runners(tmp_path, new_store):
    new_store(tmp_path)
    check = f"""
import sys, mlflow
from lever_flow import tracking
from lever_flow.workflow import queries
mlflow.set_tracking_uri("sqlite:///{tmp_path / "mlflow.db"}")
with mlflow.start_run(tags={{tracking.tag("kind"): "explain"}}) as run:
    pass
try:
    queries.find_recordings(run.info.run_id)
except queries.RecordingNotFound:  # it has none: what matters is what looking for them loaded
    pass
"""
    script = tmp_path / "look.py"
    script.write_text(
        check + "print(sorted(m for m in sys.modules if m.split('.')[0] in ('shap', 'numba') "
        "or m.startswith('lever_flow.workflow.stages.')))\n"
    )
    looked = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, cwd=tmp_path)
    assert looked.stdout.strip().splitlines()[-1] == "[]", looked.stderr[-1500:]
