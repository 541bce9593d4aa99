"""The ``explain`` stage: SHAP attributions of the deployed policy over one deploy episode, with the checks
that make them trustworthy, tracked in MLflow (everything is written first, then logged in one go)."""

from __future__ import annotations

import csv
import json
import time
from pathlib import Path

import mlflow
import numpy as np

from envs.task import ACTION_NAMES, ACTION_SIZE, STATE_NAMES
from lever_flow import stopping, tracking
from lever_flow.agent import history
from lever_flow.episodes.record import plain_json
from lever_flow.episodes.review import load_episodes, recording_id
from lever_flow.explain import attributions as explain
from lever_flow.explain import plots as explain_plots
from lever_flow.explain.recording import save_recording
from lever_flow.workflow import registry
from lever_flow.workflow.artefacts import (
    DEPLOY_EPISODES_DIR,
    EXPLAIN_CHECKS,
    EXPLAIN_DIR,
    EXPLAIN_RECORDING,
    GROUPED_SECOND_SHAP_VALUES,
    GROUPED_SHAP_VALUES,
    SECOND_SHAP_VALUES,
    SHAP_VALUES,
)
from lever_flow.workflow.errors import WorkflowError
from lever_flow.workflow.kinds import Upstream, needed_upstream
from lever_flow.workflow.schema import ExplainParams


def run_explain_stage(params: ExplainParams, upstream: list[Upstream]) -> dict[str, float]:
    """Explain one episode of the upstream deploy stage inside the active MLflow run."""
    deploy = needed_upstream("explain", upstream)
    records = load_episodes(deploy.run_id, DEPLOY_EPISODES_DIR)
    background_episodes = _check_episodes(params, deploy.run_id, len(records))
    train_run = mlflow.get_run(deploy.run_id).data.tags.get(tracking.tag("policy_from"))
    if train_run is None:
        raise WorkflowError(f"deploy run {deploy.run_id} has no {tracking.tag('policy_from')} tag")
    with stopping.work_folder() as workdir:
        logged = registry.train_run_policy(train_run, workdir)
        policy = explain.explainable(logged)
        remembered = logged.history_size // ACTION_SIZE  # the last actions in its input (agent/history.py)
        inputs = [history.policy_inputs(r.states, r.actions, remembered)[:-1] for r in records]
        background = np.concatenate([inputs[i] for i in background_episodes])
        states = inputs[params.explained_episode]  # what the policy acted on
        names = history.input_names(STATE_NAMES, ACTION_NAMES, remembered)
        # with params.torch_threads (the engine sets them: KINDS["explain"].threads_key)
        deep, deep_seconds = _timed(explain.deep_attributions, policy, background, states, names)
        second, second_seconds = _timed(
            explain.permutation_attributions,
            policy,
            background,
            states,
            **params.second_estimator.model_dump(),  # masker, max_evals, background_samples, seed
            feature_names=names,
        )
        agreement = explain.rank_agreement(deep, second)
        # the plots read by physical feature, each action summed over its lags (the per-lag values kept)
        groups = history.input_groups(STATE_NAMES, ACTION_NAMES, remembered)
        grouped = [explain.grouped(a, groups) for a in (deep, second)] if remembered else None
        correlation = explain.feature_correlation(background)
        checks = {
            "deploy_run": deploy.run_id,
            "policy_from": train_run,
            "explained_episode": params.explained_episode,
            "background_episodes": background_episodes,
            "additivity_error": {a.estimator: a.additivity_error for a in (deep, second)},
            "rank_agreement": agreement,
            "correlated_pairs": explain.correlated_pairs(correlation, deep.feature_names),
            "constant_features": [n for n, r in zip(deep.feature_names, correlation) if np.isnan(r).all()],
            "seconds": {deep.estimator: deep_seconds, second.estimator: second_seconds},
        }
        out = Path(workdir) / EXPLAIN_DIR
        out.mkdir()
        _write_outputs(out, params, (deep, second), grouped, correlation)
        (out / EXPLAIN_CHECKS).write_text(json.dumps(plain_json(checks), indent=2))
        episode = recording_id(deploy.run_id, DEPLOY_EPISODES_DIR, params.explained_episode)
        save_recording((grouped or [deep])[0], out / EXPLAIN_RECORDING, episode)
        mlflow.log_artifacts(str(out), artifact_path=EXPLAIN_DIR)  # all of it, once everything is written
    metrics = {tracking.METRIC_EXPLAIN_ADDITIVITY: deep.additivity_error}
    for action, values in agreement.items():
        metrics[f"{tracking.METRIC_EXPLAIN_AGREEMENT}/{action}"] = values["importance_spearman"]
    seconds = {"perf/explain_deep_s": deep_seconds, "perf/explain_second_s": second_seconds}
    mlflow.log_metrics({**metrics, **seconds})
    mlflow.set_tag(tracking.tag("policy_from"), train_run)
    return metrics


def _timed(function, *args, **kwargs):
    start = time.perf_counter()
    result = function(*args, **kwargs)
    return result, time.perf_counter() - start


def _check_episodes(params: ExplainParams, run_id: str, count: int) -> list[int]:
    """The background episodes, after refusing indices the deploy run does not have."""
    if count == 0:
        raise WorkflowError(f"deploy run {run_id} has no episodes under {DEPLOY_EPISODES_DIR}/ to explain")
    if params.explained_episode >= count:
        raise WorkflowError(
            f"explained_episode {params.explained_episode}: deploy run {run_id} has episodes 0-{count - 1}"
        )
    if params.background_episodes is None:
        background = [i for i in range(count) if i != params.explained_episode]
        if not background:
            raise WorkflowError(f"deploy run {run_id} has one episode: none is left for the background")
        return background
    for index in params.background_episodes:
        if index >= count:
            raise WorkflowError(
                f"background_episodes {index}: deploy run {run_id} has episodes 0-{count - 1}"
            )
    return list(params.background_episodes)


def _write_outputs(
    out: Path,
    params: ExplainParams,
    per_input: tuple[explain.Attributions, explain.Attributions],
    grouped: list[explain.Attributions] | None,
    correlation: np.ndarray,
) -> None:
    """Both estimators' attributions per input, and grouped by physical feature where there are lags;
    the plots of the grouped ones (or of the inputs, when each is a feature)."""
    deep, second = per_input
    deep.save(out / SHAP_VALUES)
    second.save(out / SECOND_SHAP_VALUES)
    if grouped is not None:
        grouped[0].save(out / GROUPED_SHAP_VALUES)
        grouped[1].save(out / GROUPED_SECOND_SHAP_VALUES)
    shown_deep, shown_second = grouped or per_input
    for a, action in enumerate(deep.action_names):
        explain_plots.force_over_time(shown_deep, a, out / f"force_{action}.png", top_k=params.top_k)
        explain_plots.force_html(shown_deep, a, out / f"force_{action}.html")
    explain_plots.importance_bars(shown_deep, out / "importance.png")
    explain_plots.importance_bars(shown_second, out / "importance_second.png")
    with open(out / "correlation.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["feature", *deep.feature_names])
        for name, row in zip(deep.feature_names, correlation):
            writer.writerow([name, *(f"{v:.4f}" if np.isfinite(v) else "" for v in row)])
    explain_plots.correlation_heatmap(correlation, deep.feature_names, out / "correlation.png")
