"""Measuring the connected arm (``lever-flow measure``): on the emulator as a reality profile, the measurement
recovers that profile's latency and stiffness, names it, and logs it; the arm ends with its torque off."""

import numpy as np
import pytest
from helpers import lever_flow
from mlflow.tracking import MlflowClient

from envs.emulator.process import EmulatorProcess
from envs.hardware import measure
from envs.hardware.robot import HardwareConfig
from envs.hardware.sim import HardwareSim
from envs.reality import FTDI_LATENCY_TIMER, PROFILES
from lever_flow import tracking


def _measured(reality: str) -> tuple[measure.ArmMeasurement, list[str]]:
    with EmulatorProcess(HardwareConfig(), reality=reality) as emulator:
        arm = HardwareSim(emulator.config, emulated=True)
        try:
            measurement = measure.measure_arm(arm)
        finally:
            arm.close()
    return measurement, emulator.lines


@pytest.mark.parametrize("reality", ["soft_servos", "gain_spread", "usb_latency", "worn"])
def test_the_measurement_recovers_an_emulated_profiles_latency_and_stiffness_within_20_percent(reality):
    measurement, said = _measured(reality)
    arm = PROFILES[reality]
    stiffness = measure.fitted_stiffness(measurement)
    fitted = [stiffness[joint] for joint in measure.MEASURED_JOINTS]
    np.testing.assert_allclose(fitted, arm.servo_stiffness, rtol=0.2)
    # a profile without latency is measured as a small part of the one it would have
    assert abs(measurement.latency - arm.command_latency) <= 0.2 * max(
        arm.command_latency, FTDI_LATENCY_TIMER
    )
    assert measure.nearest_profiles(measurement.latency, stiffness)[0] == reality
    moved = [float(np.max(np.abs(r.moved))) for r in measurement.responses]
    assert max(moved) <= measure.STEP * 1.5, moved  # a small move: no more than the step and its overshoot
    assert said[-5:] == [f"torque {i} off" for i in (11, 12, 13, 14, 15)]


def test_the_command_logs_the_measurement_with_its_plot_and_names_the_nearest_profile(tmp_path, new_store):
    new_store(tmp_path)
    result = lever_flow(tmp_path, "measure", "-S", "deploy.emulator_reality=soft_servos", timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "nearest reality profile: soft_servos" in result.stdout
    client = MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    run = client.get_run(result.stdout.split()[-1])
    assert run.info.status == "FINISHED"
    assert run.data.tags[tracking.NEAREST_PROFILE_TAG] == "soft_servos"
    assert run.data.params["emulator_reality"] == "soft_servos"
    assert 0.4 <= run.data.metrics[f"{tracking.METRIC_ARM_STIFFNESS}/joint3"] <= 0.6
    logged = {a.path for a in client.list_artifacts(run.info.run_id, "arm")}
    assert logged == {"arm/measurement.json", "arm/step_responses.png"}


def test_a_bad_setting_is_refused_in_one_line_before_anything_moves(tmp_path):
    result = lever_flow(tmp_path, "measure", "-S", "deploy.emulator_reality=glass", timeout=120)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert "glass" in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "mlflow.db").exists()
