"""SHAP explanations: exact on policies with a known answer, additive on the real policy, and the explain
stage end to end on a temporary MLflow store (a train run's checkpoint, a deploy run's episodes)."""

import json
import subprocess
import sys
from pathlib import Path

import mlflow
import numpy as np
import pydantic
import pytest
import torch
from mlflow.entities import RunStatus
from mlflow.tracking import MlflowClient

from envs.mujoco_sim import LeverMuJoCoEnv
from envs.task import (
    ACTION_NAMES,
    PAPER_TEST_EPISODES,
    REWARD_RANGE,
    STATE_NAMES,
    STATE_SIZE,
    TaskConfig,
    compute_reward,
)
from lever_flow import tracking
from lever_flow.agent import history
from lever_flow.agent.agent import Agent, on_tensors
from lever_flow.agent.config import AgentConfig
from lever_flow.episodes.files import recording_id
from lever_flow.episodes.record import run_episode
from lever_flow.episodes.recording import RERUN_APP_ID
from lever_flow.episodes.review import log_episodes
from lever_flow.explain import attributions as explain
from lever_flow.explain.recording import entity_path
from lever_flow.workflow import artefacts, engine, kinds
from lever_flow.workflow.artefacts import DEPLOY_EPISODES_DIR
from lever_flow.workflow.errors import WorkflowError
from lever_flow.workflow.loader import dump_workflow
from lever_flow.workflow.schema import ExplainParams
from lever_flow.workflow.stages.train import log_policy

HORIZON = 20  # short episodes keep DeepExplainer (one backward per step and action) quick
EPISODES = 5  # the paper's: four for the background, one explained
RERUN = Path(sys.executable).parent / "rerun"


REWARD = on_tensors(compute_reward)  # the lever task's reward, which these agents never train on


def _states(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(n, STATE_SIZE)).astype(np.float32)


def test_shaps_kernels_run_as_plain_python_and_numba_is_left_as_it_was():
    check = """
import sys
import numba
from numba.core.registry import CPUDispatcher
from lever_flow.explain import plots as explain_plots
jitted = [f"{n}.{k}" for n, m in list(sys.modules.items()) if n.startswith("shap") and m
          for k, v in vars(m).items() if isinstance(v, CPUDispatcher)]
users = numba.njit(lambda x: x + 1)
print(len(jitted), numba.config.DISABLE_JIT, isinstance(users, CPUDispatcher), users(1))
"""
    out = subprocess.run([sys.executable, "-c", check], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["0", "0", "True", "2"]  # no shap kernel to compile, the user's compiled


def test_a_linear_policy_gets_its_exact_shapley_values_from_both_estimators():
    torch.manual_seed(0)
    linear = torch.nn.Linear(STATE_SIZE, 4)
    background, states = _states(80), _states(10, seed=1)
    w, b = linear.weight.detach().double().numpy(), linear.bias.detach().double().numpy()
    exact = (states - background.mean(0))[:, :, None] * w.T[None]  # w_i (x_i - E[x_i]): (steps, 20, 4)
    deep = explain.deep_attributions(linear, background, states)
    assert deep.values.shape == (10, STATE_SIZE, 4)
    assert np.allclose(deep.values, exact, atol=1e-5)
    assert np.allclose(deep.expected, w @ background.mean(0) + b, atol=1e-5)
    assert deep.additivity_error < 1e-5
    for masker in ("independent", "correlation"):  # Shapley and Owen values agree on an additive model
        second = explain.permutation_attributions(
            linear, background, states, max_evals=100, background_samples=len(background), masker=masker
        )
        assert np.allclose(second.values, exact, atol=1e-5) and second.additivity_error < 1e-5
        agreement = explain.rank_agreement(deep, second)
        assert all(a["importance_spearman"] == pytest.approx(1.0) for a in agreement.values())


def _agent(hidden_sizes: tuple[int, ...], states: np.ndarray, seed: int = 0) -> Agent:
    """An untrained agent whose normalisers have seen ``states`` (so normalisation does something)."""
    torch.manual_seed(seed)
    agent = Agent(AgentConfig(hidden_sizes=hidden_sizes), STATE_SIZE - 1, 1, 4, HORIZON, REWARD_RANGE, REWARD)
    agent.observation_normalizer.update(torch.as_tensor(states[:, :-1]))
    agent.goal_normalizer.update(torch.as_tensor(states[:, -1:]))
    return agent


def test_the_explainable_policy_is_the_policy_and_its_attributions_add_up():
    states = _states(200) * np.linspace(0.01, 1.0, STATE_SIZE, dtype=np.float32)
    policy = _agent((256, 256, 256), states).state_policy()
    model = explain.explainable(policy)
    far = torch.as_tensor(_states(500, seed=2) * 3)  # many beyond the normaliser's +-5 clip
    assert torch.allclose(model(far), policy(far), atol=1e-5)
    background, explained = states[:40], states[100:110]
    deep = explain.deep_attributions(model, background, explained)
    assert deep.additivity_error < 1e-4
    # the policy module as it is (functional clamp and tanh) is not additive under DeepExplainer
    with pytest.warns(UserWarning, match="unrecognized nn.Module"):
        raw = explain.deep_attributions(policy, background, explained)
    assert raw.additivity_error > 100 * deep.additivity_error


def test_a_policy_with_memory_is_explained_by_physical_feature_and_its_grouped_values_still_add_up():
    remembered = 2  # its last two actions after the state (agent/history.py)
    torch.manual_seed(0)
    config = AgentConfig(hidden_sizes=(64, 64), previous_actions=remembered)
    memory = remembered * len(ACTION_NAMES)
    agent = Agent(config, STATE_SIZE - 1 + memory, 1, 4, HORIZON, REWARD_RANGE, REWARD)
    inputs = _states(200) @ np.eye(STATE_SIZE, STATE_SIZE + memory, dtype=np.float32)
    inputs[:, STATE_SIZE:] = np.random.default_rng(1).uniform(-1, 1, (200, memory))
    observed = [*range(STATE_SIZE - 1), *range(STATE_SIZE, STATE_SIZE + memory)]  # the actor's observation
    agent.observation_normalizer.update(torch.as_tensor(inputs[:, observed]))
    agent.goal_normalizer.update(torch.as_tensor(inputs[:, [STATE_SIZE - 1]]))
    policy = agent.state_policy()
    model = explain.explainable(policy)
    assert torch.allclose(model(torch.as_tensor(inputs)), policy(torch.as_tensor(inputs)), atol=1e-5)
    names = history.input_names(STATE_NAMES, ACTION_NAMES, remembered)
    deep = explain.deep_attributions(model, inputs[:40], inputs[100:110], names)
    grouped = explain.grouped(deep, history.input_groups(STATE_NAMES, ACTION_NAMES, remembered))
    assert grouped.feature_names == (*STATE_NAMES, *(f"previous_{a}" for a in ACTION_NAMES))
    assert deep.additivity_error < 1e-4 and grouped.additivity_error < 1e-4
    lags = [names.index(f"gripper@t-{lag}") for lag in (1, 2)]
    np.testing.assert_allclose(grouped.values[:, -1], deep.values[:, lags].sum(1))
    np.testing.assert_array_equal(grouped.states[:, -1], deep.states[:, lags[0]])  # the newest lag


def test_feature_correlation_marks_constant_features_and_finds_correlated_pairs():
    x = _states(300)
    x[:, 1] = 2 * x[:, 0] + 0.01 * x[:, 2]
    x[:, 13] = 0.2
    corr = explain.feature_correlation(x)
    assert corr[0, 1] == pytest.approx(1.0, abs=1e-3) and abs(corr[0, 3]) < 0.2
    assert np.isnan(corr[13]).all() and np.isnan(corr[:, 13]).all()
    pairs = explain.correlated_pairs(corr, STATE_NAMES)
    assert pairs[0]["features"] == [STATE_NAMES[0], STATE_NAMES[1]]


def test_explain_params_refuse_an_episode_both_explained_and_in_the_background():
    with pytest.raises(pydantic.ValidationError, match="both explained and in the background"):
        ExplainParams(explained_episode=1, background_episodes=[0, 1])
    with pytest.raises(pydantic.ValidationError):
        ExplainParams(explained_episode=-1)


# --- the stage, on a temporary MLflow store ---------------------------------------------------------------

# The deploy stage declares ten episodes and its run recorded the paper's five: what the explain stage
# checks at load time (the declared ones) and at run time (the recorded ones) differ.
DECLARED = 10
WORKFLOW = {
    "name": "explain-test",
    "stages": {
        "train": {"kind": "train"},
        "deploy": {"kind": "deploy", "needs": ["train"], "params": {"episodes": [{"goal": 0.3}] * DECLARED}},
        "explain": {
            "kind": "explain",
            "needs": ["deploy"],
            "params": {"second_estimator": {"max_evals": 100}},
        },
    },
}


@pytest.fixture(scope="module")
def store(tmp_path_factory, new_store):
    """A workflow run whose deploy stage finished: five MuJoCo episodes of a policy whose actor is one
    linear layer (then tanh), deployed from the policy model a train run logged."""
    root = tmp_path_factory.mktemp("explain")
    new_store(root)
    uri = f"sqlite:///{root / 'mlflow.db'}"
    with pytest.MonkeyPatch.context() as patch:
        patch.chdir(root)
        tracking.configure(uri)
        env = LeverMuJoCoEnv(TaskConfig(horizon=HORIZON))
        warmup = _agent((), np.zeros((1, STATE_SIZE), np.float32))
        seen = run_episode(env, warmup.state_policy(), options=PAPER_TEST_EPISODES[0]).states
        agent = _agent((), seen)
        policy = agent.state_policy()
        records = [run_episode(env, policy, options=o) for o in PAPER_TEST_EPISODES[:EPISODES]]
        env.close()
        experiment = tracking.experiment_id(WORKFLOW["name"])
        with mlflow.start_run(experiment_id=experiment, run_name="train") as train:
            log_policy(agent)
        workflow_tags = {tracking.tag("workflow"): WORKFLOW["name"]}
        with mlflow.start_run(experiment_id=experiment, tags=workflow_tags) as parent:
            mlflow.log_text(dump_workflow(WORKFLOW), artefacts.WORKFLOW)
            deploy_tags = {tracking.tag("stage"): "deploy", tracking.tag("policy_from"): train.info.run_id}
            with mlflow.start_run(experiment_id=experiment, nested=True, tags=deploy_tags) as deploy:
                log_episodes(records, DEPLOY_EPISODES_DIR)
        yield {
            "root": root,
            "uri": uri,
            "parent": parent.info.run_id,
            "deploy": deploy.info.run_id,
            "policy": policy,
            "records": records,
        }


def _explain(store, *overrides: str) -> list[str]:
    said: list[str] = []
    loaded = engine.workflow_of_run(store["parent"], overrides, store["uri"])
    engine.run_workflow(
        loaded, tracking_uri=store["uri"], resume_run_id=store["parent"], only="explain", echo=said.append
    )
    return said


def _explain_runs(store) -> list:
    client = MlflowClient(store["uri"])
    runs = client.search_runs(
        [client.get_experiment_by_name(WORKFLOW["name"]).experiment_id],
        filter_string=f"tags.`{tracking.tag('stage')}` = 'explain'",
        order_by=["attributes.start_time DESC"],
    )
    return runs


def _known_answer(policy, background: np.ndarray, states: np.ndarray) -> np.ndarray:
    """DeepLIFT's rescale rule on tanh(W clip((x - mean) / std) + b), averaged over the background:
    each feature's share of the linear part's change, times tanh's average slope over that change."""
    goal_policy = policy.policy
    mean = torch.cat([goal_policy.observation_normalizer.mean, goal_policy.goal_normalizer.mean]).double()
    std = torch.cat([goal_policy.observation_normalizer.std, goal_policy.goal_normalizer.std]).double()
    layer = goal_policy.actor.net[0]
    w, b = layer.weight.detach().double().numpy(), layer.bias.detach().double().numpy()
    clip = goal_policy.observation_normalizer.clip

    def normalised(x):
        return np.clip((x - mean.numpy()) / std.numpy(), -clip, clip)

    cx, cr = normalised(states.astype(np.float64)), normalised(background.astype(np.float64))
    zx, zr = cx @ w.T + b, cr @ w.T + b  # (steps, 4), (refs, 4)
    slope = (np.tanh(zx)[:, None] - np.tanh(zr)[None]) / (zx[:, None] - zr[None])  # (steps, refs, 4)
    share = (cx[:, None, :, None] - cr[None, :, :, None]) * w.T[None, None]  # (steps, refs, 20, 4)
    return (share * slope[:, :, None, :]).mean(1)


def test_the_stage_reproduces_the_known_answer_and_logs_everything(store):
    said = _explain(store)
    assert said[0].startswith("explain: running") and said[-1].startswith("explain: done"), said
    run = _explain_runs(store)[0]
    assert run.info.status == "FINISHED"
    assert run.data.tags[tracking.tag("policy_from")]
    client = MlflowClient(store["uri"])
    local = Path(client.download_artifacts(run.info.run_id, "explain", str(store["root"] / "dl")))
    names = {p.name for p in local.iterdir()}
    assert {
        "shap_values.npz",
        "shap_values_second.npz",
        "importance_second.png",
        "importance.png",
        "correlation.csv",
        "correlation.png",
        "checks.json",
        "attributions.rrd",
        *(f"force_{a}.png" for a in ACTION_NAMES),
        *(f"force_{a}.html" for a in ACTION_NAMES),
    } <= names
    attributions = explain.Attributions.load(local / "shap_values.npz")
    records = store["records"]
    background = np.concatenate([r.states[:-1] for r in records[1:]])  # default: all but episode 0
    states = records[0].states[:-1]
    assert attributions.values.shape == (HORIZON, STATE_SIZE, 4)
    assert attributions.feature_names == STATE_NAMES and attributions.action_names == ACTION_NAMES
    assert np.allclose(attributions.states, states)
    assert np.allclose(attributions.outputs, records[0].actions, atol=1e-5)  # what the policy did
    assert np.allclose(attributions.values, _known_answer(store["policy"], background, states), atol=1e-4)
    metrics = run.data.metrics
    assert metrics[tracking.METRIC_EXPLAIN_ADDITIVITY] < 1e-4
    for action in ACTION_NAMES:
        assert -1 <= metrics[f"{tracking.METRIC_EXPLAIN_AGREEMENT}/{action}"] <= 1
    checks = json.loads((local / "checks.json").read_text())
    assert checks["background_episodes"] == [1, 2, 3, 4] and checks["deploy_run"] == store["deploy"]
    assert set(checks["rank_agreement"]) == set(ACTION_NAMES)
    assert (local / "force_gripper.html").read_text().lstrip().lower().startswith("<html")
    header = (local / "correlation.csv").read_text().splitlines()[0].split(",")
    assert header == ["feature", *STATE_NAMES]


def test_the_attributions_are_a_valid_rerun_recording_of_the_explained_episode(store):
    _explain(store, "explain.explained_episode=2", "explain.background_episodes=[0, 1]")
    run = _explain_runs(store)[0]
    client = MlflowClient(store["uri"])
    path = client.download_artifacts(run.info.run_id, "explain/attributions.rrd", str(store["root"] / "rrd"))
    verify = subprocess.run([str(RERUN), "rrd", "verify", path], capture_output=True, text=True, timeout=60)
    assert verify.returncode == 0, verify.stderr
    printed = subprocess.run([str(RERUN), "rrd", "print", path], capture_output=True, text=True, timeout=60)
    assert printed.returncode == 0, printed.stderr
    assert RERUN_APP_ID in printed.stdout
    assert recording_id(store["deploy"], DEPLOY_EPISODES_DIR, 2) in printed.stdout
    assert entity_path("gripper", "lever_angle") in printed.stdout


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (("explain.explained_episode=7",), "explained_episode 7: deploy run {deploy} has episodes 0-4"),
        (
            ("explain.background_episodes=[1, 9]",),
            "background_episodes 9: deploy run {deploy} has episodes 0-4",
        ),
    ],
)
def test_an_episode_index_the_deploy_run_lacks_fails_the_run_before_anything_is_logged(
    store, overrides, message
):
    before = len(_explain_runs(store))
    parent = MlflowClient(store["uri"]).get_run(store["parent"]).info.status
    with pytest.raises(WorkflowError, match=message.format(deploy=store["deploy"])):
        _explain(store, *overrides)  # beyond the five recorded, among the ten declared: it loads
    runs = _explain_runs(store)
    assert len(runs) == before + 1
    failed = runs[0]
    assert failed.info.status == RunStatus.to_string(RunStatus.FAILED)
    assert MlflowClient(store["uri"]).list_artifacts(failed.info.run_id) == []
    # the stage run was added to the workflow run, whose own record stays as it was
    assert MlflowClient(store["uri"]).get_run(store["parent"]).info.status == parent


def test_a_deploy_run_without_episodes_is_refused(store):
    from lever_flow.workflow.stages.explain import run_explain_stage

    client = MlflowClient(store["uri"])
    with mlflow.start_run(
        experiment_id=client.get_experiment_by_name(WORKFLOW["name"]).experiment_id
    ) as empty:
        pass
    upstream = [kinds.Upstream("deploy", "deploy", empty.info.run_id)]
    with mlflow.start_run() as run:
        with pytest.raises(WorkflowError, match=f"deploy run {empty.info.run_id} has no episodes"):
            run_explain_stage(ExplainParams(), upstream)
    assert client.list_artifacts(run.info.run_id) == []
    with pytest.raises(WorkflowError, match="needs a deploy stage"):
        run_explain_stage(ExplainParams(), [])


def test_the_stage_command_says_a_bad_index_in_one_line_and_exits_2(store):
    from typer.testing import CliRunner

    from lever_flow.cli import app

    args = ["stage", "explain", "--run-id", store["parent"], "--tracking-uri", store["uri"]]
    result = CliRunner().invoke(app, [*args, "-S", "explain.explained_episode=5"])
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.exit_code == 2 and len(lines) == 1, result.output
    assert f"explained_episode 5: deploy run {store['deploy']} has episodes 0-4" in lines[0]
    assert _explain_runs(store)[0].info.status == "FAILED"
    before = len(_explain_runs(store))
    result = CliRunner().invoke(app, [*args, "-S", f"explain.explained_episode={DECLARED}"])
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.exit_code == 2 and len(lines) == 1, result.output
    assert f"<workflow run {store['parent']}>/workflow.yaml" in lines[0]
    assert (
        f"episode {DECLARED} is not among the {DECLARED} episodes (0-9) of deploy stage 'deploy'" in lines[0]
    )
    assert len(_explain_runs(store)) == before  # refused before a run started
