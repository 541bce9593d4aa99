"""ROBOTIS's official SDK against the emulator over real pseudo-terminals, and our packet codec against the
e-Manual's published example packets."""

import time

import dynamixel_sdk as sdk
import pytest

from envs.emulator import protocol2 as p2
from envs.emulator.process import EmulatorProcess
from envs.hardware import xm430
from envs.hardware.robot import HardwareConfig

# Protocol 2.0 examples of the ROBOTIS e-Manual (ID 1)
EMANUAL = {
    "ping": ("FF FF FD 00 01 03 00 01 19 4E", (1, p2.PING, b"")),
    "ping status (model 1030, firmware 38)": (
        "FF FF FD 00 01 07 00 55 00 06 04 26 65 5D",
        (1, p2.STATUS, bytes([0, 0x06, 0x04, 0x26])),
    ),
    "read present position": (
        "FF FF FD 00 01 07 00 02 84 00 04 00 1D 15",
        (1, p2.READ, bytes([0x84, 0, 4, 0])),
    ),
    "read status (166)": (
        "FF FF FD 00 01 08 00 55 00 A6 00 00 00 8C C0",
        (1, p2.STATUS, bytes([0, 0xA6, 0, 0, 0])),
    ),
    "write goal position 512": (
        "FF FF FD 00 01 09 00 03 74 00 00 02 00 00 CA 89",
        (1, p2.WRITE, bytes([0x74, 0, 0, 2, 0, 0])),
    ),
    "sync read present position of IDs 1, 2": (
        "FF FF FD 00 FE 09 00 82 84 00 04 00 01 02 CE FA",
        (0xFE, p2.SYNC_READ, bytes([0x84, 0, 4, 0, 1, 2])),
    ),
    "sync write goal positions 150 and 170": (
        "FF FF FD 00 FE 11 00 83 74 00 04 00 01 96 00 00 00 02 AA 00 00 00 82 87",
        (0xFE, p2.SYNC_WRITE, bytes([0x74, 0, 4, 0, 1, 0x96, 0, 0, 0, 2, 0xAA, 0, 0, 0])),
    ),
}


@pytest.mark.parametrize("name", sorted(EMANUAL))
def test_packets_encode_and_decode_as_the_e_manual_publishes_them(name):
    published, (servo_id, instruction, params) = EMANUAL[name]
    wire = bytes.fromhex(published)
    assert p2.encode(servo_id, instruction, params) == wire
    # split across reads and after line noise, as bytes arrive from a port
    decoder = p2.Decoder()
    assert decoder.feed(b"\x00\xff" + wire[:5]) == []
    (packet,) = decoder.feed(wire[5:])
    assert (packet.servo_id, packet.instruction, packet.params, packet.crc_ok) == (
        servo_id,
        instruction,
        params,
        True,
    )


def test_byte_stuffing_hides_a_header_inside_parameters_and_round_trips():
    params = bytes([0xFF, 0xFF, 0xFD, 0x01])
    wire = p2.encode(1, p2.WRITE, params)
    assert bytes([0xFF, 0xFF, 0xFD, 0xFD]) in wire[7:] and int.from_bytes(wire[5:7], "little") == 8
    handler = sdk.PacketHandler(2.0)  # the SDK's own stuffing gives the same packet
    sdk_packet = [0] * 7 + [p2.WRITE, *params] + [0, 0]
    sdk_packet[5] = 7
    stuffed = handler.addStuffing(sdk_packet)
    assert bytes(stuffed[7:-2]) == wire[7:-2]
    (packet,) = p2.Decoder().feed(wire)
    assert packet.params == params and packet.crc_ok
    corrupt = wire[:-1] + bytes([wire[-1] ^ 1])
    assert not p2.Decoder().feed(corrupt)[0].crc_ok


@pytest.fixture(scope="module")
def bus():
    """The emulator's servo bus, opened with the SDK as a user's script would."""
    with EmulatorProcess(HardwareConfig()) as emulator:
        port = sdk.PortHandler(emulator.config.dynamixel_port)
        assert port.openPort() and port.setBaudRate(xm430.BAUD_RATE)
        yield port, sdk.PacketHandler(2.0)
        port.closePort()


def test_every_servo_answers_ping_with_the_xm430_model_number_and_others_do_not(bus):
    port, handler = bus
    for servo_id in xm430.SERVO_IDS:
        assert handler.ping(port, servo_id) == (xm430.MODEL_NUMBER, sdk.COMM_SUCCESS, 0)
        model, result, _ = handler.read2ByteTxRx(port, servo_id, xm430.ADDR_MODEL_NUMBER)
        assert (model, result) == (xm430.MODEL_NUMBER, sdk.COMM_SUCCESS)
    assert handler.ping(port, 16)[1] == sdk.COMM_RX_TIMEOUT
    found, result = handler.broadcastPing(port)
    assert result == sdk.COMM_SUCCESS and sorted(found) == list(xm430.SERVO_IDS)


def test_writes_change_the_control_table_and_refused_writes_say_why(bus):
    port, handler = bus
    assert handler.write1ByteTxRx(port, 11, xm430.ADDR_TORQUE_ENABLE, 1) == (sdk.COMM_SUCCESS, 0)
    assert handler.read1ByteTxRx(port, 11, xm430.ADDR_TORQUE_ENABLE)[0] == 1
    # the EEPROM is locked while the torque is on; the model number is the servo's own
    _, error = handler.write1ByteTxRx(port, 11, xm430.ADDR_OPERATING_MODE, xm430.POSITION_MODE)
    assert error == p2.ERROR_ACCESS
    assert handler.write2ByteTxRx(port, 12, xm430.ADDR_MODEL_NUMBER, 7)[1] == p2.ERROR_ACCESS
    assert handler.write1ByteTxRx(port, 11, xm430.ADDR_TORQUE_ENABLE, 0) == (sdk.COMM_SUCCESS, 0)
    assert handler.write1ByteTxRx(port, 11, xm430.ADDR_OPERATING_MODE, 5) == (sdk.COMM_SUCCESS, 0)
    assert handler.read1ByteTxRx(port, 11, xm430.ADDR_OPERATING_MODE)[0] == 5


def _sync_read(port, handler) -> dict[int, tuple[float, float]]:
    reader = sdk.GroupSyncRead(port, handler, xm430.ADDR_PRESENT_VELOCITY, 8)
    for servo_id in xm430.SERVO_IDS:
        assert reader.addParam(servo_id)
    assert reader.txRxPacket() == sdk.COMM_SUCCESS
    return {
        servo_id: (
            xm430.raw_to_rad(xm430.signed32(reader.getData(servo_id, xm430.ADDR_PRESENT_POSITION, 4))),
            xm430.signed32(reader.getData(servo_id, xm430.ADDR_PRESENT_VELOCITY, 4)) * xm430.VELOCITY_UNIT,
        )
        for servo_id in xm430.SERVO_IDS
    }


def test_sync_read_gives_the_arm_at_rest_and_sync_write_moves_a_joint(bus):
    port, handler = bus
    before = _sync_read(port, handler)
    assert before[12][0] == pytest.approx(-1.0, abs=0.02)  # the emulator starts at ROBOTIS's home pose
    assert all(abs(velocity) < 0.2 for _, velocity in before.values())
    writer = sdk.GroupSyncWrite(port, handler, xm430.ADDR_GOAL_POSITION, 4)
    goal = xm430.rad_to_raw(0.0)
    assert writer.addParam(14, list(goal.to_bytes(4, "little")))
    assert handler.write1ByteTxRx(port, 14, xm430.ADDR_TORQUE_ENABLE, 1) == (sdk.COMM_SUCCESS, 0)
    assert writer.txPacket() == sdk.COMM_SUCCESS
    moving = False
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline:
        now = _sync_read(port, handler)
        moving |= abs(now[14][1]) > 0.1
        if abs(now[14][0]) < 0.02:
            break
        time.sleep(0.05)
    assert abs(now[14][0]) < 0.02 and moving, now[14]
    assert now[12][0] == pytest.approx(before[12][0], abs=0.05)  # the others stay where they were
    assert handler.write1ByteTxRx(port, 14, xm430.ADDR_TORQUE_ENABLE, 0) == (sdk.COMM_SUCCESS, 0)


def test_an_emulated_usb_latency_is_measured_on_the_serial_port():
    """The profile's 16 ms latency timer: every reply of the bus comes 8-24 ms late, as through a U2D2."""
    rounds = {}
    for reality in ("nominal", "usb_latency"):
        with EmulatorProcess(HardwareConfig(), reality=reality) as emulator:
            port = sdk.PortHandler(emulator.config.dynamixel_port)
            assert port.openPort() and port.setBaudRate(xm430.BAUD_RATE)
            handler = sdk.PacketHandler(2.0)
            times = []
            for _ in range(20):
                start = time.perf_counter()
                _sync_read(port, handler)
                times.append(time.perf_counter() - start)
            port.closePort()
        rounds[reality] = sorted(times)[len(times) // 2]
    added = rounds["usb_latency"] - rounds["nominal"]
    assert 0.008 <= added <= 0.026, rounds
