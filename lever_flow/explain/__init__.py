"""Why the policy acts as it does: SHAP attributions of its actions, their plots and their Rerun recording
(``config.py`` is light: the workflow schema reads it without loading SHAP)."""
