"""Virtual SMBus and edge_sim bus specifics that the driver tests do not reach."""

from __future__ import annotations

import errno
import os
import shutil
import tempfile

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hil_sim.clock import SimClock
from hil_sim.devices.can_bus import CAN_ERR_BUSOFF, CAN_ERR_RESTARTED, EdgeSimBus
from hil_sim.devices.i2c import VirtualMPU6050, VirtualSMBus


def chip_bus():
    clock = SimClock()
    chip = VirtualMPU6050(lambda t: (np.array([0.0, 0.0, 9.81]), np.zeros(3)), clock, noise=0.0)
    return VirtualSMBus({0x68: chip}), chip, clock


def test_smbus_limits_and_closed_bus_behave_like_smbus2():
    bus, chip, clock = chip_bus()
    with pytest.raises(ValueError, match="32"):
        bus.read_i2c_block_data(0x68, 0x3B, 33)
    with pytest.raises(OSError) as info:
        bus.read_byte_data(0x69, 0x75)
    assert info.value.errno == errno.EREMOTEIO
    bus.write_byte_data(0x68, 0x6B, 0x00)
    clock.sleep(0.01)
    assert bus.read_word_data(0x68, 0x3F) == (chip.regs[0x3F] | chip.regs[0x40] << 8)  # SMBus words: first byte is the low one
    with bus:
        pass
    with pytest.raises(OSError):
        bus.read_byte_data(0x68, 0x75)


def test_who_am_i_and_data_registers_are_read_only():
    bus, chip, _ = chip_bus()
    bus.write_byte_data(0x68, 0x75, 0x12)
    bus.write_byte_data(0x68, 0x3B, 0x34)
    assert bus.read_byte_data(0x68, 0x75) == 0x68 and chip.regs[0x3B] == 0


def test_fifo_overflow_flag_is_cleared_by_reading_int_status():
    bus, chip, clock = chip_bus()
    bus.write_byte_data(0x68, 0x6B, 0x01)
    bus.write_byte_data(0x68, 0x23, 0x78)
    bus.write_byte_data(0x68, 0x6A, 0x40)
    clock.sleep(0.2)  # 200 samples × 12 bytes at 1 kHz: far over 1024 bytes
    assert (bus.read_i2c_block_data(0x68, 0x72, 2)[0] << 8 | bus.read_i2c_block_data(0x68, 0x72, 2)[1]) == 1024
    assert bus.read_byte_data(0x68, 0x3A) & 0x10
    assert not bus.read_byte_data(0x68, 0x3A) & 0x10


def awake_chip_bus():
    bus, chip, clock = chip_bus()
    bus.write_byte_data(0x68, 0x6B, 0x01)
    clock.sleep(0.01)
    return bus, chip, clock


def test_signal_path_reset_keeps_the_data_registers():
    # Register 104: "Note: This register does not clear the sensor registers."
    bus, chip, _ = awake_chip_bus()
    before = bytes(bus.read_i2c_block_data(0x68, 0x3B, 14))
    assert before[4:6] != bytes(2)  # +1 g on z
    bus.write_byte_data(0x68, 0x68, 0x07)  # GYRO_RESET | ACCEL_RESET | TEMP_RESET
    assert bytes(bus.read_i2c_block_data(0x68, 0x3B, 14)) == before


def test_user_ctrl_sig_cond_reset_clears_the_data_registers():
    # Register 106 SIG_COND_RESET: resets the signal paths "and also clears the sensor registers"; self-clearing.
    bus, chip, _ = awake_chip_bus()
    bus.write_byte_data(0x68, 0x6A, 0x01)
    assert bytes(bus.read_i2c_block_data(0x68, 0x3B, 14)) == bytes(14)
    assert bus.read_byte_data(0x68, 0x6A) & 0x01 == 0


@pytest.mark.parametrize("burst", [False, True])
def test_int_status_data_ready_clears_on_read(burst):
    # Register 58: "Each bit will clear after the register is read."
    bus, chip, clock = awake_chip_bus()

    def int_status():
        return bus.read_i2c_block_data(0x68, 0x3A, 3)[0] if burst else bus.read_byte_data(0x68, 0x3A)

    assert int_status() & 0x01
    assert not int_status() & 0x01  # no new sample since the read: cleared
    clock.sleep(0.002)  # 1 kHz: new samples
    assert int_status() & 0x01


@pytest.mark.parametrize("transfer", [
    lambda bus: bus.write_byte_data(0x68, 0x80, 0x01),
    lambda bus: bus.write_byte_data(0x68, 0xFF, 0x01),
    lambda bus: bus.read_byte_data(0x68, 0x80),
    lambda bus: bus.read_i2c_block_data(0x68, 0x90, 4),
    lambda bus: bus.read_i2c_block_data(0x68, 0x7C, 8),  # runs past 0x7F
    lambda bus: bus.write_i2c_block_data(0x68, 0x7E, [0, 0, 0]),
], ids=["write-0x80", "write-0xff", "read-0x80", "block-read-0x90", "block-read-past-0x7f", "block-write-past-0x7f"])
def test_a_register_that_does_not_exist_nacks_like_the_bus(transfer):
    bus, chip, _ = awake_chip_bus()
    regs_before = bytes(chip.regs)
    with pytest.raises(OSError) as info:
        transfer(bus)
    assert info.value.errno == errno.EREMOTEIO  # the Pi's I2C controller reports every NACK so
    assert bytes(chip.regs) == regs_before  # refused whole: no partial write


#: deep runs: EDGE_HYPOTHESIS_EXAMPLES=5000 pytest ...
HYPOTHESIS_EXAMPLES = int(os.environ.get("EDGE_HYPOTHESIS_EXAMPLES", "50"))

_bus_ops = st.lists(st.tuples(
    st.sampled_from(["read_byte", "write_byte", "read_block", "write_block", "read_word"]),
    st.integers(-2, 0x100),  # register: the map's 0x00..0x7F, and beyond
    st.integers(0, 0xFF),  # value
    st.integers(0, 40),  # block length (smbus2 caps it at 32)
    st.floats(0.0, 0.05),  # sim seconds before the transfer
), max_size=60)


@settings(max_examples=HYPOTHESIS_EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(ops=_bus_ops)
def test_any_transfer_sequence_gets_an_answer_or_the_bus_errors_only(ops):
    """The virtual chip answers whatever a driver sends with data, OSError (a NACK) or smbus2's own
    ValueError (block over 32 bytes): never IndexError, never a hang, and its memory stays bounded."""
    bus, chip, clock = chip_bus()
    for op, register, value, length, dt_s in ops:
        clock.sleep(dt_s)
        too_long = op in ("read_block", "write_block") and length > 32
        nack = not too_long and _leaves_the_map(op, register, length)
        try:
            if op == "read_byte":
                assert 0 <= bus.read_byte_data(0x68, register) <= 0xFF
            elif op == "write_byte":
                bus.write_byte_data(0x68, register, value)
            elif op == "read_block":
                assert len(bus.read_i2c_block_data(0x68, register, length)) == length
            elif op == "write_block":
                bus.write_i2c_block_data(0x68, register, [value] * length)
            else:
                assert 0 <= bus.read_word_data(0x68, register) <= 0xFFFF
            assert not nack and not too_long, "expected the transfer to be refused"
        except OSError as exc:
            assert nack and exc.errno == errno.EREMOTEIO
        except ValueError as exc:
            assert too_long and "32" in str(exc)
        assert len(chip.regs) == 0x80 and len(chip.fifo) <= 1024
        assert chip.regs[0x75] == 0x68


def _leaves_the_map(op: str, register: int, length: int) -> bool:
    """True when a transfer touches an address outside 0x00..0x7F (FIFO_R_W reads do not increment)."""
    if op in ("read_byte", "write_byte") or (op == "read_block" and register == 0x74):
        last = register
    else:
        last = register + max(2 if op == "read_word" else length, 1) - 1
    return register < 0 or last > 0x7F


@pytest.fixture
def root():
    r = tempfile.mkdtemp(prefix="es", dir="/tmp")
    yield r
    shutil.rmtree(r, ignore_errors=True)


def test_edge_sim_broadcasts_to_every_peer_and_optionally_to_itself(root):
    a = can.Bus(interface="edge_sim", channel="c", root=root, receive_own_messages=True)
    b = can.Bus(interface="edge_sim", channel="c", root=root)
    c = can.Bus(interface="edge_sim", channel="c", root=root)
    other = can.Bus(interface="edge_sim", channel="d", root=root)
    try:
        a.send(can.Message(arbitration_id=0x1ABCDE, is_extended_id=True, data=b"\x01\x02"))
        for bus in (a, b, c):
            m = bus.recv(1.0)
            assert m.arbitration_id == 0x1ABCDE and m.is_extended_id and bytes(m.data) == b"\x01\x02" and m.dlc == 2
        assert other.recv(0.05) is None
    finally:
        for bus in (a, b, c, other):
            bus.shutdown()
    assert os.listdir(os.path.join(root, "c")) == []


def test_remote_frames_keep_their_dlc_and_data_frames_their_bytes(root):
    """A remote frame has no data but asks for `dlc` bytes: the DLC must cross the wire (python-can's
    back-to-back suite checks it); a data frame whose DLC differs from its length keeps both."""
    a = can.Bus(interface="edge_sim", channel="r", root=root)
    b = can.Bus(interface="edge_sim", channel="r", root=root)
    try:
        a.send(can.Message(arbitration_id=0x200, is_extended_id=False, is_remote_frame=True, dlc=4))
        m = b.recv(1.0)
        assert m.is_remote_frame and m.dlc == 4 and bytes(m.data) == b""
        a.send(can.Message(arbitration_id=0x201, is_extended_id=False, data=b"\x01\x02\x03", dlc=8, check=False))
        m = b.recv(1.0)
        assert m.dlc == 8 and bytes(m.data) == b"\x01\x02\x03"
        a.send(can.Message(arbitration_id=0x202, is_fd=True, data=bytes(range(48))))
        m = b.recv(1.0)
        assert m.is_fd and m.dlc == 48 and bytes(m.data) == bytes(range(48))
    finally:
        a.shutdown()
        b.shutdown()


def test_error_frames_move_the_receiver_to_bus_off_and_back(root):
    ecu = can.Bus(interface="edge_sim", channel="e", root=root)
    dev = can.Bus(interface="edge_sim", channel="e", root=root)
    try:
        ecu.signal_error(CAN_ERR_BUSOFF)
        assert dev.recv(1.0).is_error_frame and dev.state == can.BusState.ERROR
        with pytest.raises(can.CanOperationError, match="bus-off"):
            dev.send(can.Message(arbitration_id=1, data=b"x", is_extended_id=False))
        ecu.signal_error(CAN_ERR_RESTARTED)
        dev.recv(1.0)
        assert dev.state == can.BusState.ACTIVE
        dev.send(can.Message(arbitration_id=1, data=b"x", is_extended_id=False))
        assert ecu.recv(1.0).arbitration_id == 1
    finally:
        ecu.shutdown()
        dev.shutdown()


def test_stale_sockets_of_dead_peers_are_cleaned_and_overruns_counted(root):
    os.makedirs(os.path.join(root, "s"))
    dead = os.path.join(root, "s", "999999-0.sock")
    import socket

    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(dead)
    s.close()  # the file stays, nobody listens: a crashed process's leftover
    tx = EdgeSimBus("s", root=root)
    rx = EdgeSimBus("s", root=root)
    try:
        tx.send(can.Message(arbitration_id=2, data=bytes(8), is_extended_id=False))
        assert not os.path.exists(dead)
        for _ in range(20000):  # nobody reads rx: its buffer fills, then frames are dropped, never blocking
            tx.send(can.Message(arbitration_id=3, data=bytes(8), is_extended_id=False))
        assert tx.dropped > 0
        n = 0
        while rx.recv(0) is not None:
            n += 1
        assert 100 < n < 20001
    finally:
        tx.shutdown()
        rx.shutdown()
        tx.shutdown()


def test_channel_names_are_plain():
    with pytest.raises(can.CanInitializationError):
        EdgeSimBus("../escape")


def test_specific_force_of_a_pitched_body_at_rest_and_in_free_fall():
    import math

    from hil_sim.devices.i2c import specific_force

    theta = math.radians(30)  # pitched nose-up about y
    body_from_world = np.array([[math.cos(theta), 0, -math.sin(theta)], [0, 1, 0], [math.sin(theta), 0, math.cos(theta)]])
    np.testing.assert_allclose(specific_force([0, 0, 0], np.eye(3)), [0, 0, 9.80665])
    np.testing.assert_allclose(specific_force([0, 0, 0], body_from_world), 9.80665 * np.array([-math.sin(theta), 0, math.cos(theta)]))
    np.testing.assert_allclose(specific_force([0, 0, -9.80665], body_from_world), 0, atol=1e-12)  # free fall reads zero


def test_brown_out_resets_the_chip_silently_once():
    from hil_sim.faults import Fault, FaultSchedule

    clock = SimClock()
    faults = FaultSchedule([Fault("brown_out", onset_s=0.5, duration_s=0.0, target="imu")])
    chip = VirtualMPU6050(lambda t: (np.array([0.0, 0.0, 9.81]), np.zeros(3)), clock, faults=faults, name="imu")
    bus = VirtualSMBus({0x68: chip})
    for register, value in ((0x6B, 0x01), (0x1C, 0x10), (0x19, 4)):
        bus.write_byte_data(0x68, register, value)
    clock.sleep_until(0.49)
    assert bytes(bus.read_i2c_block_data(0x68, 0x3B, 6)) != bytes(6)
    clock.sleep_until(0.51)
    assert bus.read_byte_data(0x68, 0x6B) == 0x40  # no transfer failed, the chip is simply back at reset
    assert bus.read_byte_data(0x68, 0x1C) == 0 and bus.read_byte_data(0x68, 0x19) == 0
    assert bytes(bus.read_i2c_block_data(0x68, 0x3B, 14)) == bytes(14)
    bus.write_byte_data(0x68, 0x6B, 0x01)
    clock.sleep(0.01)
    assert bus.read_byte_data(0x68, 0x6B) == 0x01  # once: woken again, it stays awake
    assert bytes(bus.read_i2c_block_data(0x68, 0x3B, 6)) != bytes(6)
