"""Figures of an explanation: the paper's force plot over an episode per action, the global importance
ranking, the background's feature correlations (PNG), and shap's interactive force plot (HTML)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no display

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from lever_flow.explain.attributions import Attributions, shap  # noqa: E402  (shap as explain imports it)

RED, BLUE = plt.get_cmap("Reds"), plt.get_cmap("Blues")


def force_over_time(attributions: Attributions, action: int, path: str | Path, top_k: int = 6) -> None:
    """Per-step contributions of every feature to one action, stacked where they meet the output
    (as shap's force plot, over time): red bands push the action up from below, blue bands push it
    down from above; the ``top_k`` features by mean |attribution| are shaded apart and labelled."""
    values = attributions.values[:, :, action]
    output = attributions.outputs[:, action]
    steps = np.arange(len(values))
    order = np.argsort(-np.abs(values).mean(0))  # most important first, nearest the output line
    fig, ax = plt.subplots(figsize=(12, 4.5))
    for sign, cmap in ((1, RED), (-1, BLUE)):
        part = np.clip(sign * values, 0, None)  # this feature's push in this direction, >= 0
        edge = output.copy()
        for rank, feature in enumerate(order):
            # red bands grow downwards from the output, blue upwards: each ends where it pushed to
            nxt = edge - sign * part[:, feature]
            shade = 0.85 - 0.5 * rank / max(top_k, 1) if rank < top_k else 0.25
            ax.fill_between(steps, edge, nxt, color=cmap(shade), linewidth=0)
            if rank < top_k and part[:, feature].max() > 0:
                t = int(np.argmax(part[:, feature]))
                if part[t, feature] > 0.04 * (np.abs(values).sum(1).max() or 1):
                    ax.annotate(
                        attributions.feature_names[feature],
                        (t, (edge[t] + nxt[t]) / 2),
                        ha="left" if t < 0.1 * len(steps) else "right" if t > 0.9 * len(steps) else "center",
                        va="center",
                        fontsize=7,
                        color="white" if shade > 0.6 else "black",
                    )
            edge = nxt
    ax.plot(steps, output, color="black", linewidth=1.2, label="policy output f(x)")
    ax.axhline(attributions.expected[action], color="grey", linestyle="--", label="expected value E[f(x)]")
    ax.set_xlabel("step")
    ax.set_ylabel(attributions.action_names[action])
    ax.set_title(
        f"SHAP over the episode: {attributions.action_names[action]} "
        f"(red pushes up, blue pushes down; {attributions.estimator})"
    )
    ax.legend(loc="upper right", fontsize=8)
    ax.set_xlim(steps[0] - 0.5, steps[-1] + 0.5)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def force_html(attributions: Attributions, action: int, path: str | Path) -> None:
    """shap's interactive force plot over the episode's steps, as a self-contained HTML page."""
    plot = shap.plots.force(
        attributions.expected[action],
        attributions.values[:, :, action],
        features=attributions.states,
        feature_names=list(attributions.feature_names),
        out_names=attributions.action_names[action],
        show=False,
    )
    shap.save_html(str(path), plot)


def importance_bars(attributions: Attributions, path: str | Path) -> None:
    """Global ranking: mean |attribution| of every feature, stacked over the actions, largest on top."""
    importance = attributions.importance  # (features, actions)
    order = np.argsort(importance.sum(1))  # barh draws bottom-up
    fig, ax = plt.subplots(figsize=(8, 6))
    left = np.zeros(len(order))
    for a, name in enumerate(attributions.action_names):
        ax.barh(np.arange(len(order)), importance[order, a], left=left, label=name)
        left += importance[order, a]
    ax.set_yticks(np.arange(len(order)), [attributions.feature_names[i] for i in order], fontsize=8)
    ax.set_xlabel("mean |SHAP value| over the episode")
    ax.set_title(f"Global feature importance ({attributions.estimator})")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def correlation_heatmap(corr: np.ndarray, names: tuple[str, ...], path: str | Path) -> None:
    """The background's feature correlation matrix; constant features (undefined) in grey."""
    fig, ax = plt.subplots(figsize=(8, 7))
    cmap = plt.get_cmap("RdBu_r").with_extremes(bad="lightgrey")
    image = ax.imshow(np.ma.masked_invalid(corr), cmap=cmap, vmin=-1, vmax=1)
    ax.set_xticks(range(len(names)), names, rotation=90, fontsize=7)
    ax.set_yticks(range(len(names)), names, fontsize=7)
    ax.set_title("Correlation of the state features in the background (grey: constant)")
    fig.colorbar(image, ax=ax, shrink=0.8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
