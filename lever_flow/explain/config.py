"""The explain room's settings that the workflow schema needs, kept free of SHAP and torch."""

from __future__ import annotations

from typing import Literal

# how the second estimator masks features: one by one (Shapley values, the independence DeepExplainer
# assumes), or in the hierarchy of the background's feature correlations, so that correlated features
# enter coalitions together (Owen values)
Masker = Literal["independent", "correlation"]
