"""SHAP attributions of a policy over its states: DeepExplainer as in the paper, a model-agnostic second
estimator on the same background, their agreement, and the background's feature correlations.

No MLflow here: arrays in, arrays out (the explain stage tracks them, ``explain_plots`` draws them).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path
from typing import get_args

import numba
import numpy as np
import torch
from scipy.stats import spearmanr
from torch import nn

from envs.task import ACTION_NAMES, STATE_NAMES
from lever_flow.agent.networks import StatePolicy
from lever_flow.explain.config import Masker

# shap's numba kernels compile for ~6 s in every process that explains, and at our sizes (a 100-step episode,
# 20 features, 400 background states) they run no faster compiled (benchmarks/explain_speed.py): shap is
# imported with them as plain Python. Only its own functions are made so; numba is left as it was.
_jit_disabled, numba.config.DISABLE_JIT = numba.config.DISABLE_JIT, True
try:
    import shap
finally:
    numba.config.DISABLE_JIT = _jit_disabled

DEEP = "deep"  # DeepExplainer (DeepLIFT rescale on a reference distribution), the paper's estimator
PERMUTATION = "permutation"  # shap's model-agnostic PermutationExplainer, interventional Shapley values


@dataclass
class Attributions:
    """Attributions of each state feature to each action at every explained step.

    ``values[t, i, a]`` is feature ``i``'s contribution to action ``a`` at step ``t``; with
    ``expected[a]`` (the mean output over the background) they add up to ``outputs[t, a]``.
    """

    values: np.ndarray  # (steps, features, actions)
    expected: np.ndarray  # (actions,)
    states: np.ndarray  # (steps, features), the explained inputs
    outputs: np.ndarray  # (steps, actions), the explained module's outputs at ``states``
    estimator: str
    feature_names: tuple[str, ...] = STATE_NAMES
    action_names: tuple[str, ...] = ACTION_NAMES

    def __post_init__(self):
        if self.values.shape[1:] != (len(self.feature_names), len(self.action_names)):
            raise ValueError(
                f"{self.values.shape[1]} features x {self.values.shape[2]} actions of attributions, "
                f"{len(self.feature_names)} x {len(self.action_names)} names"
            )

    @property
    def additivity_error(self) -> float:
        """max |sum of attributions + expected value - output| over steps and actions."""
        return float(np.abs(self.values.sum(1) + self.expected - self.outputs).max())

    @property
    def importance(self) -> np.ndarray:
        """Global importance: mean |attribution| over the steps, (features, actions)."""
        return np.abs(self.values).mean(0)

    def save(self, path: str | Path) -> None:
        np.savez_compressed(path, **{f.name: np.asarray(getattr(self, f.name)) for f in fields(self)})

    @classmethod
    def load(cls, path: str | Path) -> Attributions:
        with np.load(path) as data:
            arrays = {f.name: data[f.name] for f in fields(cls)}
        names = {key: tuple(str(n) for n in arrays[key]) for key in ("feature_names", "action_names")}
        return cls(**{**arrays, **names, "estimator": str(arrays["estimator"])})


def grouped(attributions: Attributions, groups: dict[str, list[int]]) -> Attributions:
    """The same attributions summed within each group of inputs (a physical feature over its lags): still
    adding up to the outputs; each group's input is its first (the newest lag)."""
    indices = list(groups.values())
    return Attributions(
        values=np.stack([attributions.values[:, i].sum(1) for i in indices], 1),
        expected=attributions.expected,
        states=attributions.states[:, [i[0] for i in indices]],
        outputs=attributions.outputs,
        estimator=attributions.estimator,
        feature_names=tuple(groups),
        action_names=attributions.action_names,
    )


def explainable(policy: StatePolicy) -> nn.Sequential:
    """The same function as ``policy``, built only from modules DeepExplainer has DeepLIFT rules for.

    DeepExplainer hooks ``nn.Module``s; the policy's functional ``clamp`` (normaliser clip) and
    ``torch.tanh`` would fall back to plain gradients and break additivity. Here the normaliser is a
    ``Linear`` and its clip ``clamp(z, -c, c) = relu(z + c) - relu(z - c) - c`` a ``Linear``-``ReLU``-
    ``Linear``; the actor's layers follow, then ``nn.Tanh``.
    """
    goal_policy = policy.policy
    observation, goal = goal_policy.observation_normalizer, goal_policy.goal_normalizer
    if observation.clip != goal.clip:
        raise ValueError("observation and goal normalisers clip differently")
    clip = observation.clip
    mean = torch.cat([observation.mean, goal.mean]).float()
    std = torch.cat([observation.std, goal.std]).float()
    size = mean.shape[0]
    # the artefact's inputs (observation, goal, memory) in the actor's order (observation, memory, goal)
    own, goals = policy.observation_size, policy.goal_size
    reorder = torch.eye(size)[[*range(own), *range(own + goals, size), *range(own, own + goals)]]
    shifted = nn.Linear(size, 2 * size)  # [z + c, z - c] with z = (x - mean) / std
    clipped = nn.Linear(2 * size, size)  # relu(z + c) - relu(z - c) - c
    eye = torch.eye(size)
    with torch.no_grad():
        shifted.weight.copy_(torch.cat([torch.diag(1 / std) @ reorder] * 2))
        shifted.bias.copy_(torch.cat([-mean / std + clip, -mean / std - clip]))
        clipped.weight.copy_(torch.cat([eye, -eye], 1))
        clipped.bias.fill_(-clip)
    actor_layers = [layer for layer in goal_policy.actor.net]  # state order = the actor's cat order
    return nn.Sequential(shifted, nn.ReLU(), clipped, *actor_layers, nn.Tanh()).eval()


def _outputs(model: nn.Module, states: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return model(torch.as_tensor(states, dtype=torch.float32)).numpy().astype(np.float64)


def deep_attributions(
    model: nn.Module, background: np.ndarray, states: np.ndarray, feature_names: tuple[str, ...] = STATE_NAMES
) -> Attributions:
    """DeepExplainer attributions of ``model`` (states -> actions) at ``states`` against ``background``;
    ``feature_names``: of the states' entries."""
    explainer = shap.DeepExplainer(model, torch.as_tensor(background, dtype=torch.float32))
    values = explainer.shap_values(torch.as_tensor(states, dtype=torch.float32), check_additivity=False)
    return Attributions(
        values=np.asarray(values, dtype=np.float64).reshape(len(states), states.shape[1], -1),
        expected=np.atleast_1d(np.asarray(explainer.expected_value, dtype=np.float64)),
        states=np.asarray(states),
        outputs=_outputs(model, states).reshape(len(states), -1),
        estimator=DEEP,
        feature_names=feature_names,
    )


def permutation_attributions(
    model: nn.Module,
    background: np.ndarray,
    states: np.ndarray,
    max_evals: int = 500,
    background_samples: int = 100,
    seed: int = 0,
    masker: Masker = "independent",
    feature_names: tuple[str, ...] = STATE_NAMES,
) -> Attributions:
    """PermutationExplainer attributions on the same background (at most ``background_samples`` of its
    rows, drawn by shap): model-agnostic estimates from ``max_evals`` model evaluations per step, whose
    sums match the outputs exactly. ``masker``: see ``config.Masker``."""

    def predict(x: np.ndarray) -> np.ndarray:
        return _outputs(model, x)

    if masker == "independent":
        masking = shap.maskers.Independent(background, max_samples=background_samples)
    elif masker == "correlation":
        masking = shap.maskers.Partition(background, max_samples=background_samples, clustering="correlation")
    else:
        raise ValueError(f"masker {masker!r}: expected one of {', '.join(get_args(Masker))}")
    explainer = shap.PermutationExplainer(predict, masking, seed=seed)
    explanation = explainer(states, max_evals=max_evals, silent=True)
    base = np.asarray(explanation.base_values, dtype=np.float64).reshape(len(states), -1)
    return Attributions(
        values=np.asarray(explanation.values, dtype=np.float64).reshape(len(states), states.shape[1], -1),
        expected=base[0],
        states=np.asarray(states),
        outputs=predict(states).reshape(len(states), -1),
        estimator=PERMUTATION if masker == "independent" else f"{PERMUTATION}-{masker}",
        feature_names=feature_names,
    )


def rank_agreement(a: Attributions, b: Attributions) -> dict[str, dict[str, float]]:
    """How far two estimators agree, per action: Spearman rank correlation of their global importance
    rankings (mean |attribution| per feature), and the median over steps of the per-step Spearman
    correlation of the signed attributions; over the features either estimator credits at all."""
    agreement = {}
    for k, action in enumerate(a.action_names):
        # features neither estimator credits (constant over background and episode) would agree trivially
        used = (a.importance[:, k] > 0) | (b.importance[:, k] > 0)
        ranking = _spearman(a.importance[used, k], b.importance[used, k])
        per_step = np.array([_spearman(x[used, k], y[used, k]) for x, y in zip(a.values, b.values)])
        defined = per_step[np.isfinite(per_step)]
        agreement[action] = {
            "importance_spearman": ranking,
            "per_step_spearman_median": float(np.median(defined)) if len(defined) else float("nan"),
        }
    return agreement


def _spearman(x: np.ndarray, y: np.ndarray) -> float:
    if np.ptp(x) == 0 or np.ptp(y) == 0:  # a constant ranking: correlation undefined
        return float("nan")
    return float(spearmanr(x, y).statistic)


def feature_correlation(background: np.ndarray) -> np.ndarray:
    """Pearson correlation of the state features over the background; NaN where a feature is constant."""
    x = np.asarray(background, dtype=np.float64)
    centred = x - x.mean(0)
    std = centred.std(0)
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = (centred.T @ centred) / len(x) / np.outer(std, std)
    corr[std == 0, :] = np.nan
    corr[:, std == 0] = np.nan
    return corr


def correlated_pairs(corr: np.ndarray, names: tuple[str, ...], threshold: float = 0.8) -> list[dict]:
    """Feature pairs whose |correlation| is at least ``threshold``, strongest first."""
    pairs = [
        {"features": [names[i], names[j]], "correlation": float(corr[i, j])}
        for i in range(len(names))
        for j in range(i + 1, len(names))
        if np.isfinite(corr[i, j]) and abs(corr[i, j]) >= threshold
    ]
    return sorted(pairs, key=lambda p: -abs(p["correlation"]))
