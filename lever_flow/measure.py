"""``lever-flow measure``: the connected arm (or the emulator as a reality profile) measured, fitted to the
model and logged in MLflow with a plot, in a run of its own in the ``arm-measurements`` experiment."""

from __future__ import annotations

from dataclasses import dataclass

import mlflow
import numpy as np
from matplotlib.figure import Figure  # the object API: no pyplot state, no GUI backend

from envs.hardware.measure import (
    ArmMeasurement,
    fitted_stiffness,
    measure_arm,
    model_response,
    nearest_profiles,
)
from envs.hardware.sim import HardwareSim
from lever_flow import owners, store, tracking
from lever_flow.workflow import artefacts
from lever_flow.workflow.errors import error_line
from lever_flow.workflow.schema import DeployParams
from lever_flow.workflow.stages.deploy import arm_config, hardware_failure


@dataclass(frozen=True)
class ArmReport:
    run_id: str
    latency: float  # s, the median round trip of a state read
    stiffness: dict[str, float]  # joint -> the model's servo gains times this answer like the arm
    nearest: list[str]  # the reality profiles nearest, best first


def measure_arm_run(params: DeployParams) -> ArmReport:
    """Measure the arm that ``params`` deploys on (``emulate``: the emulator as ``emulator_reality``); the run
    ends FAILED (with the error's line) or KILLED (Ctrl-C, SIGTERM) when the measurement does."""
    experiment = tracking.experiment_id(
        store.MEASUREMENTS_EXPERIMENT, "the arm's latency and step responses, and the nearest reality profile"
    )
    tags = {**owners.owner_tags(), tracking.tag("kind"): "measure"}
    run = mlflow.start_run(experiment_id=experiment, run_name="measure", tags=tags)
    try:
        with tracking.ending_runs(error_line):
            arm = params.model_dump(
                mode="json", include={"emulate", "emulator_reality", "emulator_faults", "hardware"}
            )
            mlflow.log_params(tracking.flatten(arm))
            with arm_config(params) as hardware:
                connected = HardwareSim(hardware, params.task.control_period, emulated=params.emulate)
                try:
                    measurement = measure_arm(connected)
                finally:
                    connected.close()  # torque off, however the measurement ends
            stiffness = fitted_stiffness(measurement)
            nearest = nearest_profiles(measurement.latency, stiffness)
            _log(measurement, stiffness, nearest)
    except Exception as error:
        if (failure := hardware_failure("measure", error)) is not None:
            raise failure from None
        raise
    return ArmReport(run.info.run_id, measurement.latency, stiffness, nearest)


def _log(measurement: ArmMeasurement, stiffness: dict[str, float], nearest: list[str]) -> None:
    trips = measurement.round_trips
    mlflow.log_metrics(
        {
            tracking.METRIC_ARM_LATENCY: measurement.latency,
            tracking.METRIC_ARM_LATENCY_P90: float(np.percentile(trips, 90)),
            **{f"{tracking.METRIC_ARM_STIFFNESS}/{joint}": value for joint, value in stiffness.items()},
        }
    )
    mlflow.set_tag(tracking.NEAREST_PROFILE_TAG, ",".join(nearest))
    mlflow.log_dict(
        {
            "pose": measurement.pose.tolist(),
            "round_trips": trips.tolist(),
            "responses": [
                {"joint": r.joint, "step": r.step, "times": r.times.tolist(), "moved": r.moved.tolist()}
                for r in measurement.responses
            ],
        },
        artefacts.ARM_MEASUREMENT,
    )
    mlflow.log_figure(_figure(measurement, stiffness), artefacts.ARM_MEASUREMENT_PLOT)


def _figure(measurement: ArmMeasurement, stiffness: dict[str, float]) -> Figure:
    """Each joint's step response beside the model's, nominal and fitted; the round trips' spread."""
    responses = measurement.responses
    figure = Figure(figsize=(4 * (len(responses) + 1), 3.2), layout="constrained")
    axes = figure.subplots(1, len(responses) + 1)
    for ax, r in zip(axes, responses):
        times = np.linspace(0.0, r.times[-1], 200)
        fitted = stiffness[r.joint]
        for scale, style, label in ((1.0, ":", "model"), (fitted, "-", f"model, gains x{fitted:.2f}")):
            pose, lever = measurement.pose, measurement.lever_position
            ax.plot(times, model_response(pose, lever, r.joint, r.step, scale, times), style, label=label)
        ax.plot(r.times, r.moved, ".", label="arm")
        ax.set(title=f"{r.joint}: step of {r.step:+.3f} rad", xlabel="s after the goal", ylabel="moved (rad)")
        ax.legend(fontsize="small")
    ax = axes[-1]
    ax.hist(measurement.round_trips * 1000, bins=20)
    ax.set(title=f"state read: median {measurement.latency * 1000:.1f} ms", xlabel="round trip (ms)")
    return figure
