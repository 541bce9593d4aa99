"""Seconds to explain one 100-step episode with each estimator of the explain stage.

    python benchmarks/explain_speed.py [--horizon 100] [--rounds 1] [--max-evals 500]
                                       [--background-samples 100] [--threads 1 2]

The policy has the paper's network sizes (actor 20-256-256-256-4, normalisers inside) with random
weights; five MuJoCo episodes of it give the states: four are the background (400 states), the first is
explained, as in the explain stage. DeepExplainer is timed at each of ``--threads`` torch threads (the
stage uses ``ExplainParams.torch_threads``). Times are wall clock, medians over rounds; the first
PermutationExplainer call is reported apart (it compiled shap's numba kernels, ~6 s, until
lever_flow.explain.attributions imported shap with them as plain Python).
Target (issue #8): DeepExplainer under 10 s. Prints a table and a final JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
import torch

from envs.mujoco_sim import LeverMuJoCoEnv
from envs.task import PAPER_TEST_EPISODES, REWARD_RANGE, TaskConfig, compute_reward
from lever_flow.agent.agent import Agent, on_tensors
from lever_flow.agent.config import AgentConfig
from lever_flow.episodes.record import run_episode
from lever_flow.explain import attributions as explain
from lever_flow.threads import torch_threads
from lever_flow.workflow.schema import ExplainParams

TARGET_DEEP_S = 10.0


def episodes(horizon: int) -> tuple[torch.nn.Module, np.ndarray, np.ndarray]:
    """The explainable policy, the background states (four episodes) and the explained states (one)."""
    torch.manual_seed(0)
    config = AgentConfig()
    agent = Agent(config, 19, 1, 4, horizon, REWARD_RANGE, on_tensors(compute_reward))
    env = LeverMuJoCoEnv(TaskConfig(horizon=horizon))
    warmup = run_episode(env, agent.state_policy(), options=PAPER_TEST_EPISODES[0]).states
    agent.observation_normalizer.update(torch.as_tensor(warmup[:, :-1]))
    agent.goal_normalizer.update(torch.as_tensor(warmup[:, -1:]))
    policy = agent.state_policy()
    records = [run_episode(env, policy, options=o) for o in PAPER_TEST_EPISODES]
    env.close()
    background = np.concatenate([r.states[:-1] for r in records[1:]])
    return explain.explainable(policy), background, records[0].states[:-1]


def timed(function, *args, **kwargs):
    start = time.perf_counter()
    result = function(*args, **kwargs)
    return time.perf_counter() - start, result


def main() -> None:
    defaults = ExplainParams()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--horizon", type=int, default=TaskConfig.horizon)
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--threads", type=int, nargs="+", default=[defaults.torch_threads, 2])
    estimator = defaults.second_estimator
    parser.add_argument("--max-evals", type=int, default=estimator.max_evals)
    parser.add_argument("--background-samples", type=int, default=estimator.background_samples)
    args = parser.parse_args()

    model, background, states = episodes(args.horizon)
    second = {"max_evals": args.max_evals, "background_samples": args.background_samples}
    compile_s, _ = timed(explain.permutation_attributions, model, background, states[:2], max_evals=50)
    deep_s: dict[int, list[float]] = {n: [] for n in args.threads}
    perm_s: list[float] = []
    for _ in range(args.rounds):  # rounds alternate the estimators, so drift in the machine hits all alike
        for threads in args.threads:
            with torch_threads(threads):
                seconds, deep = timed(explain.deep_attributions, model, background, states)
            deep_s[threads].append(seconds)
        with torch_threads(defaults.torch_threads):
            seconds, perm = timed(explain.permutation_attributions, model, background, states, **second)
        perm_s.append(seconds)
    agreement = explain.rank_agreement(deep, perm)
    deep_median = {n: float(np.median(times)) for n, times in deep_s.items()}
    stage_deep_s = deep_median.get(defaults.torch_threads, min(deep_median.values()))
    result = {
        "steps": len(states),
        "background_states": len(background),
        "deep_s_by_threads": deep_median,
        "deep_s": stage_deep_s,
        "permutation_s": float(np.median(perm_s)),
        "permutation_first_call_compile_s": compile_s,
        "permutation": second,
        "deep_additivity_error": deep.additivity_error,
        "permutation_additivity_error": perm.additivity_error,
        "importance_spearman_min": min(a["importance_spearman"] for a in agreement.values()),
        "deep_target_s": TARGET_DEEP_S,
        "deep_meets_target": stage_deep_s < TARGET_DEEP_S,
        "load_average_1min": os.getloadavg()[0],
    }
    print(f"explain one {len(states)}-step episode against {len(background)} background states")
    print(f"{'estimator':<44} {'seconds':>8} {'additivity error':>17}")
    for threads, seconds in deep_median.items():
        label = f"DeepExplainer, {threads} torch thread(s)"
        print(f"{label:<44} {seconds:>8.2f} {deep.additivity_error:>17.2e}")
    label = f"PermutationExplainer, {args.max_evals} evals x {args.background_samples} bg"
    print(f"{label:<44} {result['permutation_s']:>8.2f} {perm.additivity_error:>17.2e}")
    print(f"{'  + its first call in a process':<44} {compile_s:>8.2f}")
    print(f"importance-ranking agreement, min over actions: {result['importance_spearman_min']:.3f}")
    verdict = "met" if result["deep_meets_target"] else "NOT met"
    stage = f"the stage's {defaults.torch_threads} thread(s)"
    print(f"DeepExplainer at {stage}, target < {TARGET_DEEP_S:.0f} s: {verdict}")
    print(f"load average (1 min) at the end: {result['load_average_1min']:.2f} on {os.cpu_count()} cores")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
