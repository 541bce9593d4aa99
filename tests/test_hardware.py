"""The hardware path on the emulator: lever sensor parsing and calibration, the safety rules, every way an
episode can end badly (silent sensor, servo error, silent servo, Ctrl-C) leaving the torque off and the
ports closed, and clear messages for missing and busy ports."""

import dataclasses
import os
import re
import signal
import subprocess
import sys
import textwrap
import time

import dynamixel_sdk as sdk
import numpy as np
import pytest
import torch

from envs.emulator.process import EmulatorProcess
from envs.emulator.server import Fault
from envs.hardware import xm430
from envs.hardware.dynamixel import DynamixelBus
from envs.hardware.errors import HardwareError
from envs.hardware.lever_sensor import adc_to_angle, angle_to_adc, parse_line
from envs.hardware.robot import LOWER, UPPER, HardwareConfig, Robot, safe_goals
from envs.hardware.sim import hardware_env
from envs.kinematics import heading_to
from envs.task import PAPER_TEST_EPISODES, NonFiniteAction, TaskConfig
from lever_flow.episodes.record import run_episode

CONFIG = HardwareConfig()
TASK = TaskConfig(horizon=40)
# an episode whose lever the emulator's arm already faces (joint1 = 0): the quickest reset
FACING = {**PAPER_TEST_EPISODES[0], "lever_position": CONFIG.lever_position}


class Still(torch.nn.Module):
    """A policy that holds the arm (the safety paths do not depend on what the policy does)."""

    def forward(self, state):
        return torch.zeros(state.shape[0], 4)


def torque_states(emulator: EmulatorProcess, ids=xm430.SERVO_IDS) -> dict[int, int]:
    """Each servo's Torque Enable, read over the bus with the official SDK."""
    port = sdk.PortHandler(emulator.config.dynamixel_port)
    port.openPort()
    handler = sdk.PacketHandler(2.0)
    try:
        return {i: handler.read1ByteTxRx(port, i, xm430.ADDR_TORQUE_ENABLE)[0] for i in ids}
    finally:
        port.closePort()


def torque_went_on_and_off(emulator: EmulatorProcess, ids=xm430.SERVO_IDS) -> bool:
    said = emulator.lines
    return all(
        f"torque {i} on" in said and said.index(f"torque {i} off") > said.index(f"torque {i} on") for i in ids
    )


@pytest.mark.parametrize(
    ("line", "expected"),
    [("L,1234,512\r\n", (1234, 512)), ("L,0,0", (0, 0)), ("L,99,1023\r", (99, 1023))],
)
def test_lever_lines_are_parsed(line, expected):
    reading = parse_line(line)
    assert (reading.millis, reading.adc) == expected


@pytest.mark.parametrize(
    "line", ["ID,lever-flow-lever,1", "L,12", "L,a,5", "L,1,1024", "X,1,2", "", "L,1,-1"]
)
def test_anything_else_is_not_a_reading(line):
    assert parse_line(line) is None


def test_the_calibration_maps_readings_to_angles_and_back():
    zero, per_count = CONFIG.adc_zero, CONFIG.rad_per_count
    assert adc_to_angle(zero, zero, per_count) == 0.0
    for angle in (-1.3, -0.6, 0.0, 0.25, 1.0):
        assert adc_to_angle(angle_to_adc(angle, zero, per_count), zero, per_count) == pytest.approx(
            angle, abs=per_count
        )
    assert angle_to_adc(10.0, zero, per_count) == 1023 and angle_to_adc(-10.0, zero, per_count) == 0


def test_goals_stay_within_joint_limits_and_the_largest_step():
    measured = np.array([0.0, 1.45, 0.0, 0.0, 0.0])
    goals = safe_goals(np.array([4.0, 2.0, -0.5, 0.05, 5.0]), measured, max_step=0.1)
    assert goals[0] == pytest.approx(0.1)  # a step, not a jump to 4 rad
    assert goals[1] == pytest.approx(UPPER[1])  # the joint limit beats the step
    assert goals[2] == pytest.approx(-0.1) and goals[3] == pytest.approx(0.05)
    assert goals[4] == pytest.approx(UPPER[4])  # the gripper: its range, no step limit
    assert np.all(goals >= LOWER) and np.all(goals <= UPPER)


def test_the_joint_limits_come_last_even_for_a_servo_already_past_them():
    # a servo that measures past its limit (drifted, or pushed): the step from it must not carry it further
    measured = np.array([0.0, UPPER[1] + 0.2, LOWER[2] - 0.2, 0.0, 0.0])
    goals = safe_goals(np.array([0.0, UPPER[1] + 1.0, LOWER[2] - 1.0, 0.0, 0.0]), measured, max_step=0.1)
    assert goals[1] == pytest.approx(UPPER[1]) and goals[2] == pytest.approx(LOWER[2])
    assert np.all(goals >= LOWER) and np.all(goals <= UPPER)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_a_goal_that_is_not_a_number_is_refused_naming_the_servo(bad):
    goals = np.array([0.0, 0.0, bad, 0.0, 0.0])
    with pytest.raises(HardwareError, match=f"refused a goal of {bad} rad for joint3: nothing was sent"):
        safe_goals(goals, np.zeros(5), max_step=0.1)


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("max_step", -1.0, "max_step=-1.0 must be positive and at most 0.5"),
        ("max_step", 0.0, "max_step=0.0 must be positive"),
        ("max_step", float("nan"), "max_step=nan must be positive"),
        ("max_step", 2.0, "max_step=2.0 must be positive and at most 0.5"),
        ("reset_step", 0.2, "reset_step=0.2 must not exceed max_step=0.1"),
        ("lever_timeout", float("inf"), "lever_timeout=inf must be positive and at most 1"),
        ("placement_timeout", -5.0, "placement_timeout=-5.0 must be positive"),
        ("placement_tolerance", float("nan"), "placement_tolerance=nan must be positive"),
        ("identify_timeout", 0.0, "identify_timeout=0.0 must be positive"),
        (
            "servo_ids",
            (11, 12, 13, 14, 14),
            "servo_ids=(11, 12, 13, 14, 14) must be 5 different Dynamixel IDs",
        ),
        ("servo_ids", (11, 12, 13, 14, 300), "must be 5 different Dynamixel IDs (0..252)"),
        ("lever_position", (float("nan"), 0.0), "lever_position=(nan, 0.0) must be finite"),
        ("dynamixel_port", "", "dynamixel_port is empty"),
        ("lever_baud", 0, "lever_baud=0 must be positive"),
    ],
)
def test_every_safety_limit_is_checked_when_the_config_is_made(field, value, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        HardwareConfig(**{field: value})


def test_a_step_the_servo_cannot_follow_in_one_control_period_is_refused():
    HardwareConfig(max_step=0.24).check_control_period(0.05)  # 4.8 rad/s x 0.05 s
    with pytest.raises(ValueError, match=r"max_step=0.3 rad is more than an XM430 can turn in one control"):
        HardwareConfig(max_step=0.3).check_control_period(0.05)


def test_a_lever_reading_past_its_stops_ends_the_episode_as_a_sensor_fault():
    # the potentiometer's wiper loses contact mid-episode: ADC 1023, 2.36 rad against stops at +-1.3
    with EmulatorProcess(CONFIG, faults=("lever-rail@1",)) as emulator:
        env = hardware_env(emulator.config, TASK, emulated=True)
        try:
            with pytest.raises(HardwareError, match=r"reads \+2.36 rad \(ADC 1023\), past the lever's stops"):
                run_episode(env, Still(), options=FACING)
        finally:
            env.close()
        assert torque_states(emulator) == dict.fromkeys(xm430.SERVO_IDS, 0)
        assert torque_went_on_and_off(emulator)


class NotANumber(torch.nn.Module):
    """A policy that has diverged."""

    def forward(self, state):
        return torch.full((state.shape[0], 4), float("nan"))


def test_a_policy_action_that_is_not_a_number_moves_nothing_and_leaves_the_torque_off():
    with EmulatorProcess(CONFIG) as emulator:
        env = hardware_env(emulator.config, TASK, emulated=True)
        try:
            env.reset(options=FACING)
            before = env.sim.robot.observe().positions
            with pytest.raises(NonFiniteAction, match=r"the policy's action \[nan, nan, nan, nan\] is not"):
                run_episode(env, NotANumber(), options=FACING)
            after = env.sim.robot.observe().positions
        finally:
            env.close()
        # the reset walked the arm to the same start pose, and the NaN step sent nothing after it
        assert np.max(np.abs(after[:4] - before[:4])) < 0.03
        assert torque_states(emulator) == dict.fromkeys(xm430.SERVO_IDS, 0)


def test_a_missing_port_is_named():
    robot = Robot(HardwareConfig(dynamixel_port="/dev/ttyNOTHERE"))
    with pytest.raises(HardwareError, match=r"servo bus \(U2D2\): no serial port /dev/ttyNOTHERE"):
        robot.connect()
    assert robot.bus is None and robot.sensor is None


def test_a_busy_port_is_named_and_a_silent_arduino_too():
    with EmulatorProcess(CONFIG) as emulator:
        c = emulator.config
        first = DynamixelBus(c.dynamixel_port, c.dynamixel_baud, c.servo_ids, xm430.SERVO_NAMES)
        try:
            with pytest.raises(HardwareError, match=f"serial port {c.dynamixel_port} is busy"):
                DynamixelBus(c.dynamixel_port, c.dynamixel_baud, c.servo_ids, xm430.SERVO_NAMES)
        finally:
            first.close()
        # a port where nothing answers '?': not the Arduino, or no sketch on it
        master, slave = os.openpty()
        try:
            wrong = HardwareConfig(
                dynamixel_port=c.dynamixel_port, lever_port=os.ttyname(slave), identify_timeout=0.5
            )
            with pytest.raises(HardwareError, match="no 'ID,lever-flow-lever,1' reply to '\\?' within 0.5 s"):
                Robot(wrong).connect()
        finally:
            os.close(master)
            os.close(slave)
        assert torque_states(emulator) == dict.fromkeys(xm430.SERVO_IDS, 0)


def test_a_deploy_connects_to_an_emulator_that_answers_late():
    # as on a machine too busy to schedule the emulator (a sweep's other run training beside it): its
    # first answers come half a second after the deploy asks
    with EmulatorProcess(CONFIG, late=0.5) as emulator:
        env = hardware_env(emulator.config, TaskConfig(horizon=5), emulated=True)
        try:
            record = run_episode(env, Still(), options=FACING)
        finally:
            env.close()
        assert len(record.actions) == 5
        assert torque_went_on_and_off(emulator)


def test_a_servo_that_does_not_answer_at_connect_is_named():
    with EmulatorProcess(CONFIG, faults=("servo-silent:13",)) as emulator:
        with pytest.raises(HardwareError, match=r"servo 13 \(joint3\) on /dev/\S+ does not answer ping"):
            Robot(emulator.config).connect()


@pytest.mark.parametrize(
    ("fault", "message", "answering"),
    [
        ("lever-silent@1", r"lever sensor on /dev/\S+ silent for 0\.\d+ s", xm430.SERVO_IDS),
        (
            "servo-error:13@1",
            r"servo 13 \(joint3\) on /dev/\S+ reports a hardware error: overheating",
            None,
        ),
        (
            "servo-silent:12@1",
            r"servo 12 \(joint2\) on /dev/\S+ does not answer sync read",
            (11, 13, 14, 15),
        ),
    ],
)
def test_the_watchdog_ends_the_episode_and_leaves_the_torque_off(fault, message, answering):
    answering = answering or xm430.SERVO_IDS
    with EmulatorProcess(CONFIG, faults=(fault,)) as emulator:
        env = hardware_env(emulator.config, TASK, emulated=True)
        try:
            with pytest.raises(HardwareError, match=message):
                run_episode(env, Still(), options=FACING)  # the reset takes ~0.6 s: this fails in the episode
        finally:
            silent = [i for i in xm430.SERVO_IDS if i not in answering]
            if silent:  # a servo that does not answer cannot be told to turn its torque off: say so
                refused = rf"^torque may still be on, switch the arm's power off: servo {silent[0]} \("
                with pytest.raises(HardwareError, match=refused + r".* does not answer torque off"):
                    env.close()
            else:
                env.close()
        assert env.sim.robot.bus is None and env.sim.robot.sensor is None  # both ports closed
        assert torque_states(emulator, answering) == dict.fromkeys(answering, 0)
        assert torque_went_on_and_off(emulator, answering)


CTRL_C_SCRIPT = textwrap.dedent(
    """
    import signal, sys, torch
    from envs.hardware.robot import HardwareConfig
    from envs.hardware.sim import hardware_env
    from envs.task import PAPER_TEST_EPISODES, NonFiniteAction, TaskConfig
    from lever_flow.episodes.record import run_episode

    class Still(torch.nn.Module):
        def forward(self, state):
            return torch.zeros(state.shape[0], 4)

    # Ctrl-C as in a terminal, also when the suite runs in the background (where SIGINT starts ignored)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    env = hardware_env(HardwareConfig(dynamixel_port=sys.argv[1], lever_port=sys.argv[2]), TaskConfig(), True)
    print("running", flush=True)
    try:
        run_episode(env, Still(), options=PAPER_TEST_EPISODES[0])
    finally:
        env.close()
    """
)


def deploying(emulator: EmulatorProcess) -> subprocess.Popen:
    """CTRL_C_SCRIPT's deploy on ``emulator`` in a process of its own, once it is inside its episode."""
    c = emulator.config
    deploy = subprocess.Popen(
        [sys.executable, "-c", CTRL_C_SCRIPT, c.dynamixel_port, c.lever_port],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert deploy.stdout.readline().strip() == "running"
    time.sleep(1.5)  # the reset takes about a second: this is inside the episode
    return deploy


def test_ctrl_c_during_an_episode_leaves_the_torque_off():
    with EmulatorProcess(CONFIG) as emulator:
        deploy = deploying(emulator)
        deploy.send_signal(signal.SIGINT)
        _, stderr = deploy.communicate(timeout=30)
        assert deploy.returncode != 0 and "KeyboardInterrupt" in stderr
        assert torque_states(emulator) == dict.fromkeys(xm430.SERVO_IDS, 0)
        assert torque_went_on_and_off(emulator)


def test_faults_are_read_from_their_command_line_form():
    assert Fault.parse("lever-silent") == Fault("lever-silent")
    assert Fault.parse("servo-error:13@2.5") == Fault("servo-error", 13, 2.5)
    for bad, message in [
        ("nonsense", "expected KIND"),
        ("servo-error", "name a servo ID"),
        ("lever-silent:12", "name a servo ID"),
        ("servo-silent:99", "no servo 99 on the bus"),
        ("servo-error:13@soon", "expected KIND"),
    ]:
        with pytest.raises(ValueError, match=message):
            Fault.parse(bad)


def test_on_the_real_arm_the_operator_places_the_lever_and_the_reset_waits_for_the_sensor():
    with EmulatorProcess(CONFIG) as emulator:
        asked = []
        config = dataclasses.replace(emulator.config, placement_timeout=0.5)

        def operator(message: str) -> None:  # a helpful operator: puts the lever where asked
            asked.append(message)
            if len(asked) == 1:
                env.sim.robot.sensor.send("P,0.2484,0.0766,0.6")

        env = hardware_env(config, TaskConfig(horizon=5), emulated=False, say=operator)
        try:
            record = run_episode(env, Still(), options=PAPER_TEST_EPISODES[0])
            assert record.states[0, 18] == pytest.approx(0.6, abs=0.01)
            assert (
                asked[0]
                == "place the lever with its base at x=0.248 m, y=0.077 m and at +0.600 rad (within 0.03 rad)"
            )
            with pytest.raises(
                HardwareError, match=r"reads \+0\.60\d rad, not the episode's start -0\.500 rad"
            ):
                env.reset(options={**PAPER_TEST_EPISODES[2], "lever_position": (0.2484, 0.0766)})
            assert asked[1] == "place the lever at -0.500 rad (within 0.03 rad)"  # the base stays put
        finally:
            env.close()


def heading(episode: dict) -> float:
    return float(heading_to(np.asarray(episode["lever_position"])))


def test_after_an_episode_at_the_handle_the_reset_draws_back_before_it_turns_to_the_next_lever():
    # an episode that ends with the handle between the fingers (a grasping start the policy never leaves),
    # then a lever 0.69 rad round: turning there first would push the handle sideways with a finger, and
    # the arm would stall against the lever (as a deploy of the paper's episodes once did)
    holding = {**PAPER_TEST_EPISODES[3], "start": "grasp"}
    elsewhere = PAPER_TEST_EPISODES[4]
    with EmulatorProcess(CONFIG) as emulator:
        env = hardware_env(emulator.config, TaskConfig(horizon=10), emulated=True)
        try:
            run_episode(env, Still(), options=holding)
            assert env.sim.state().joint_positions[0] == pytest.approx(heading(holding), abs=0.03)
            record = run_episode(env, Still(), options=elsewhere)
            assert record.states[0, 0] == pytest.approx(heading(elsewhere), abs=0.03)  # facing the next lever
            assert record.states[0, 18] == pytest.approx(elsewhere["lever_angle"], abs=0.03)
        finally:
            env.close()


def test_an_emulator_that_cannot_start_says_why():
    with pytest.raises(HardwareError, match="the emulator did not start: error: --fault: fault 'boom'"):
        EmulatorProcess(CONFIG, faults=("boom",))


@pytest.fixture
def emulated_bus():
    """Our bus driver on a running emulator's servo port."""
    with EmulatorProcess(CONFIG) as emulator:
        c = emulator.config
        bus = DynamixelBus(c.dynamixel_port, c.dynamixel_baud, c.servo_ids, xm430.SERVO_NAMES)
        try:
            yield bus
        finally:
            bus.close()


def test_a_lost_ping_answer_is_asked_again(monkeypatch, emulated_bus):
    real, lost = emulated_bus._packets.ping, []

    def loses_the_first_answer(port, servo_id):
        if not lost:
            lost.append(servo_id)
            return 0, sdk.COMM_RX_TIMEOUT, 0
        return real(port, servo_id)

    monkeypatch.setattr(emulated_bus._packets, "ping", loses_the_first_answer)
    emulated_bus.ping_all()
    assert lost == [emulated_bus.ids[0]]


def test_a_lost_status_packet_is_asked_again_not_taken_for_a_silent_servo(monkeypatch, emulated_bus):
    real, lost = emulated_bus._packets.readRx, []

    def loses_the_first_answer(port, servo_id, length):
        if not lost:  # as the SDK's reader ends a timed-out read: the port is free again
            lost.append(servo_id)
            port.is_using = False
            return [], sdk.COMM_RX_TIMEOUT, 0
        return real(port, servo_id, length)

    monkeypatch.setattr(emulated_bus._packets, "readRx", loses_the_first_answer)
    positions, _ = emulated_bus.read_state()
    assert lost == [emulated_bus.ids[0]] and np.all(np.isfinite(positions))


ORPHAN_SCRIPT = textwrap.dedent(
    """
    import time
    from envs.emulator.process import EmulatorProcess
    from envs.hardware.robot import HardwareConfig

    emulator = EmulatorProcess(HardwareConfig())
    print(emulator.process.pid, flush=True)
    time.sleep(600)
    """
)


def serving(pid: int) -> bool:
    """Whether process ``pid`` still runs (an exited one may linger as a zombie until it is reaped)."""
    try:
        with open(f"/proc/{pid}/stat") as stat:
            return stat.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_the_emulator_exits_when_the_process_that_started_it_is_killed():
    # kill -9 cannot be caught: the deploy's cleanup never runs, so the emulator must notice by itself
    parent = subprocess.Popen([sys.executable, "-c", ORPHAN_SCRIPT], stdout=subprocess.PIPE, text=True)
    emulator_pid = int(parent.stdout.readline())
    parent.kill()
    parent.wait()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        if not serving(emulator_pid):
            return
        time.sleep(0.1)
    os.kill(emulator_pid, signal.SIGKILL)
    pytest.fail(f"emulator {emulator_pid} still serving 10 s after its parent was killed")


def test_a_servo_port_that_vanishes_mid_episode_is_one_line_and_the_cleanup_finishes():
    # the U2D2 unplugged: its port answers EIO to every read and write (the emulator's pseudo-terminal
    # closed behaves so)
    emulator = EmulatorProcess(CONFIG)
    env = hardware_env(emulator.config, TASK, emulated=True)
    try:
        env.reset(options=FACING)
        emulator.process.kill()
        emulator.process.wait()
        with pytest.raises(HardwareError, match=r"^servo bus on /dev/\S+ failed during sync (read|write)"):
            for _ in range(3):
                env.step(np.zeros(4))
        torque_off = (
            r"^torque may still be on, switch the arm's power off: servo bus on /dev/\S+ failed during "
            r"torque off of servo 11 \(joint1\): .*; servos 11, 12, 13, 14, 15 not reached$"
        )
        with pytest.raises(HardwareError, match=torque_off):
            env.close()
        assert env.sim.robot.bus is None and env.sim.robot.sensor is None  # both ports closed all the same
    finally:
        emulator.stop()


def test_the_servos_stop_by_themselves_when_the_deploying_process_is_killed():
    # kill -9: no cleanup runs, the torque stays on; the XM430's bus watchdog, set at connect, stops each
    # servo after CONFIG.bus_watchdog s without an instruction and makes its goal read-only
    with EmulatorProcess(CONFIG) as emulator:
        c = emulator.config
        deploy = deploying(emulator)
        deploy.kill()
        killed_at = time.monotonic()
        deploy.wait()
        while time.monotonic() - killed_at < 5 and sum("bus watchdog" in line for line in emulator.lines) < 5:
            time.sleep(0.05)
        stopped = [line for line in emulator.lines if line.startswith("bus watchdog")]
        assert len(stopped) == 5, emulator.lines[-10:]
        for line in stopped:  # "bus watchdog 11: stopped after 0.52 s without an instruction"
            assert (
                CONFIG.bus_watchdog
                <= float(line.split("after ")[1].split(" s")[0])
                < CONFIG.bus_watchdog + 0.5
            )
        port = sdk.PortHandler(c.dynamixel_port)
        port.openPort()
        handler = sdk.PacketHandler(2.0)
        try:
            for servo_id in xm430.SERVO_IDS:
                value, result, _ = handler.read1ByteTxRx(port, servo_id, xm430.ADDR_BUS_WATCHDOG)
                assert (result, value) == (sdk.COMM_SUCCESS, xm430.BUS_WATCHDOG_TRIPPED)
            result, error = handler.write4ByteTxRx(port, 12, xm430.ADDR_GOAL_POSITION, xm430.CENTRE)
            assert result == sdk.COMM_SUCCESS and error == 0x04  # Data Range Error: the goal is read-only
        finally:
            port.closePort()
