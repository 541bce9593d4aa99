"""Attributions as a Rerun recording that opens as one with the explained episode's 3D replay: the same
application id, recording id and step timeline, one scalar series per action and feature."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rerun as rr

from lever_flow.episodes.recording import RERUN_APP_ID, STEP_TIMELINE
from lever_flow.explain.attributions import Attributions

SHAP_ENTITY = "shap"  # /shap/<action>/<feature>


def entity_path(action: str, feature: str) -> str:
    return f"/{SHAP_ENTITY}/{action}/{feature}"


def save_recording(attributions: Attributions, path: str | Path, recording_id: str) -> None:
    """Write ``attributions`` to ``path`` (.rrd); step ``t`` is the episode's step ``t``."""
    recording = rr.RecordingStream(RERUN_APP_ID, recording_id=recording_id)
    recording.save(str(path))
    steps = rr.TimeColumn(STEP_TIMELINE, sequence=np.arange(len(attributions.values)))
    for a, action in enumerate(attributions.action_names):
        for f, feature in enumerate(attributions.feature_names):
            recording.send_columns(
                entity_path(action, feature),
                indexes=[steps],
                columns=rr.Scalars.columns(scalars=attributions.values[:, f, a]),
            )
    recording.flush()
    recording.disconnect()
