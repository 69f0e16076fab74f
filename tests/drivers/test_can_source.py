"""CanSource against the virtual ECU over edge_sim: DBC round trip, stale flags, faults, bus-off,
robustness to bad frames, publishing, and a round trip across two processes."""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import textwrap
import time

import can
import numpy as np
import pytest

from edge.drivers.can_source import CanSource, SignalMapping, load_mapping
from edge.errors import EdgeValueError
from hil_sim.clock import RealTimeClock, SimClock
from hil_sim.devices.can_node import MAPPINGS, VirtualCanNode, load_vehicle_db, vehicle_mapping
from hil_sim.faults import Fault, FaultSchedule

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@pytest.fixture
def can_root():
    # Short path: a Unix socket path must fit in 107 bytes, pytest's tmp_path may not.
    root = tempfile.mkdtemp(prefix="es", dir="/tmp")
    yield root
    shutil.rmtree(root, ignore_errors=True)


@pytest.fixture
def buses(can_root):
    made = []

    def bus(channel="veh"):
        b = can.Bus(interface="edge_sim", channel=channel, root=can_root)
        made.append(b)
        return b

    yield bus
    for b in made:
        b.shutdown()


@pytest.fixture(scope="module")
def db():
    return load_vehicle_db()


def plant_signals(mapping: SignalMapping, rng_seed: int = 0):
    """A deterministic analytic plant: each feature a sine with its own phase, inside the DBC range."""
    names = list(mapping.features) + list(mapping.targets)
    phases = np.random.default_rng(rng_seed).uniform(0, 2 * np.pi, len(names))

    def signals(t: float) -> dict[str, float]:
        out = {}
        for name, ph in zip(names, phases):
            centre, amp = (20.0, 5.0) if ("speed" in name or "vx" in name or "voltage" in name or "rpm" in name or "soc" in name) else (0.0, 0.5)
            if name in ("throttle", "brake"):
                centre, amp = 0.5, 0.3  # pedal fractions
            if name.endswith("_m"):
                centre, amp = 0.0, 0.1  # lengths (suspension deflection, road height): their DBC range is ±0.33 m
            out[name] = centre + amp * math.sin(2 * math.pi * 0.5 * t + ph)
        return out

    return signals


SENT = {
    "van": ["VAN_IMU", "VAN_CHASSIS"],
    "formula_student": ["FS_WHEEL_SPEEDS", "FS_IMU_ACCEL", "FS_IMU_GYRO", "FS_POWERTRAIN"],
    "ev_dyno": ["EV_DRIVE", "EV_BATTERY", "DYNO_BRAKE_MEAS"],
    "hybrid": ["HYBRID_IMU", "HYBRID_CHASSIS"],
    "tyre_load": ["CORNER_FL_SUSPENSION", "CORNER_FL_WHEEL"],
}


@pytest.mark.parametrize("vehicle", sorted(MAPPINGS))
def test_round_trip_through_the_dbc(vehicle, buses, db):
    clock = SimClock()
    mapping = vehicle_mapping(vehicle)
    signals = plant_signals(mapping)
    node = VirtualCanNode(buses(), db, signals, clock, messages=SENT[vehicle], signal_map=mapping)
    src = CanSource(buses(), db, mapping, clock=clock)
    for _ in range(50):
        clock.sleep(0.01)
        src.poll()
    x, stale = src.features()
    assert not stale.any()
    # every value equals the plant's value at the time its frame was due, within the DBC resolution
    for i, name in enumerate(mapping.features):
        msg_name, sig_name = mapping.features[name].split(".")
        message = db.get_message_by_name(msg_name)
        signal = message.get_signal_by_name(sig_name)
        t_sent = math.floor(clock.now() * 1000 / message.cycle_time + 1e-9) * message.cycle_time / 1000
        expected = signals(t_sent)[name]
        assert x[i] == pytest.approx(expected, abs=signal.scale * 0.51 + 1e-6), name
    assert src.stats.unknown_id == 0 and src.stats.bad_dlc == 0 and node.lost == 0


def test_frame_loss_makes_only_that_message_stale_and_it_recovers(buses, db):
    clock = SimClock()
    mapping = vehicle_mapping("van")
    faults = FaultSchedule([Fault("can_frame_loss", onset_s=0.5, duration_s=0.3, target="VAN_CHASSIS", magnitude=1.0)])
    node = VirtualCanNode(buses(), db, plant_signals(mapping), clock, messages=SENT["van"], signal_map=mapping, faults=faults)
    src = CanSource(buses(), db, mapping, clock=clock)
    history = []
    for _ in range(120):
        clock.sleep(0.01)
        src.poll()
        history.append((clock.now(), src.value("vx_mps").stale, src.value("ax_mps2").stale))
    assert not any(ax for t, _, ax in history if t > 0.1)
    stale_times = [t for t, vx, _ in history if vx]
    # stale after 3 cycles (60 ms) of silence, fresh again at the first frame after the loss window
    assert min(t for t in stale_times if t > 0.1) == pytest.approx(0.5 + 0.06, abs=0.021)
    assert max(stale_times) < 0.82
    assert node.lost == 15


def test_delay_shows_in_the_age_of_the_values(buses, db):
    clock = SimClock()
    mapping = vehicle_mapping("van")
    faults = FaultSchedule([Fault("can_delay", onset_s=0.0, magnitude=0.045)])
    node = VirtualCanNode(buses(), db, lambda t: {**plant_signals(mapping)(t), "ax_mps2": t}, clock, messages=SENT["van"], signal_map=mapping, faults=faults)
    src = CanSource(buses(), db, mapping, clock=clock)
    for _ in range(50):
        clock.sleep(0.01)
        src.poll()
    # ax carries its send time: it lags the clock by the delay plus up to one cycle
    lag = clock.now() - src.value("ax_mps2").value
    assert 0.045 <= lag <= 0.045 + 0.02 + 1e-3


def test_bus_off_is_reported_sends_held_and_recovery_counted(buses, db):
    clock = SimClock()
    mapping = vehicle_mapping("van")
    faults = FaultSchedule([Fault("bus_off", onset_s=0.5, duration_s=0.3)])
    ecu_bus = buses()
    node = VirtualCanNode(ecu_bus, db, plant_signals(mapping), clock, messages=SENT["van"], signal_map=mapping, faults=faults)
    src = CanSource(buses(), db, mapping, clock=clock, restart_after_s=0.1)
    src.start_periodic("VAN_ESTIMATE", {"RollAngle": 0.01, "SideslipAngle": -0.02, "EstimateValid": 1})
    seen_bus_off = False
    for _ in range(100):
        clock.sleep(0.01)
        src.poll()
        node.poll_received()
        if 0.55 < clock.now() < 0.8:
            seen_bus_off |= src.bus_off
            assert src.bus_off
    assert seen_bus_off and not src.bus_off
    assert src.stats.bus_off_events == 1 and src.stats.recoveries == 1
    assert src.stats.held_sends > 0
    assert src.fresh()
    t_rx, decoded = node.received["VAN_ESTIMATE"]
    assert t_rx > 0.8 and decoded["SideslipAngle"] == pytest.approx(-0.02)


def test_unknown_ids_bad_dlc_and_out_of_range_are_counted_and_dropped(buses, db):
    clock = SimClock()
    mapping = vehicle_mapping("van")
    tx = buses()
    src = CanSource(buses(), db, mapping, clock=clock)
    imu = db.get_message_by_name("VAN_IMU")
    chassis = db.get_message_by_name("VAN_CHASSIS")
    good = imu.encode({"AccelX": 1.0, "AccelY": 2.0, "RollRate": 0.1, "YawRate": 0.2})
    tx.send(can.Message(arbitration_id=imu.frame_id, data=good, is_extended_id=False))
    tx.send(can.Message(arbitration_id=0x7FF, data=bytes(8), is_extended_id=False))  # not ours
    tx.send(can.Message(arbitration_id=imu.frame_id, data=good[:5], is_extended_id=False))  # short
    # VehicleSpeed raw 0xFFFF = 655.35 m/s, outside the DBC's [0, 60]
    bad_speed = chassis.encode({"SteeringAngle": 0.1, "VehicleSpeed": 0.0, "AliveCounter": 1})
    bad_speed = bytes(bad_speed[:2]) + b"\xff\xff" + bytes(bad_speed[4:])
    tx.send(can.Message(arbitration_id=chassis.frame_id, data=bad_speed, is_extended_id=False))
    clock.sleep(0.001)
    assert src.poll() == 4
    assert src.stats.unknown_id == 1 and src.stats.bad_dlc == 1 and src.stats.out_of_range == 1
    assert src.value("ax_mps2").value == pytest.approx(1.0)
    assert math.isnan(src.value("vx_mps").value)  # dropped, never received a good one
    assert src.value("road_wheel_angle_rad").value == pytest.approx(0.1)  # the in-range signal of that frame is kept


def test_periodic_send_keeps_the_dbc_cadence_and_publish_maps_outputs(buses, db):
    clock = SimClock()
    mapping = vehicle_mapping("ev_dyno")
    listener = buses()
    src = CanSource(buses(), db, mapping, clock=clock)
    estimate = {"brake_pressure_mpa": 1.25, "estimate_valid": 1}
    task = src.start_periodic("EV_BRAKE_ESTIMATE", lambda: {"BrakePressure": estimate["brake_pressure_mpa"], "EstimateValid": 1})
    for _ in range(1000):  # 1 s polled at 1 kHz
        clock.sleep(0.001)
        src.poll()
    frames = []
    while (m := listener.recv(0)) is not None:
        frames.append(m)
    assert len(frames) == 101  # t = 0, 10 ms, ..., 1000 ms: the DBC's 10 ms
    task.stop()
    assert src.publish({"brake_pressure_mpa": 2.5})
    m = listener.recv(0)
    decoded = db.decode_message(m.arbitration_id, m.data, decode_choices=False)
    assert decoded["BrakePressure"] == pytest.approx(2.5) and decoded["EstimateValid"] == 0
    with pytest.raises(EdgeValueError, match="not in the mapping"):
        src.publish({"roll_rad": 0.1})


def test_mapping_errors_name_what_exists(tmp_path, db):
    with can.Bus(interface="virtual", channel="m1") as bus, pytest.raises(EdgeValueError, match="VAN_IMU"):
        CanSource(bus, db, SignalMapping({"x": "NOPE.Sig"}))
    with can.Bus(interface="virtual", channel="m2") as bus, pytest.raises(EdgeValueError, match="AccelX"):
        CanSource(bus, db, SignalMapping({"x": "VAN_IMU.Nope"}))
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"features": {"x": "no_dot"}}))
    with pytest.raises(EdgeValueError, match="MESSAGE.Signal"):
        load_mapping(str(bad))
    user = tmp_path / "mine.json"
    user.write_text(json.dumps({"dbc": "my_car.dbc", "features": {"speed": "VAN_CHASSIS.VehicleSpeed"}}))
    m = load_mapping(str(user))
    assert m.dbc == str(tmp_path / "my_car.dbc") and list(m.features) == ["speed"]


def test_python_can_virtual_interface_works_too(db):
    """The driver needs only a can.BusABC: python-can's own in-process virtual bus also serves."""
    clock = SimClock()
    mapping = vehicle_mapping("van")
    with can.Bus(interface="virtual", channel="vv") as node_bus, can.Bus(interface="virtual", channel="vv") as app_bus:
        node = VirtualCanNode(node_bus, db, plant_signals(mapping), clock, messages=SENT["van"], signal_map=mapping)
        src = CanSource(app_bus, db, mapping, clock=clock)
        clock.sleep(0.1)
        src.poll()
        assert src.fresh() and node.sent == 10


CHILD = textwrap.dedent(
    """
    import json, math, sys, time
    import can
    from hil_sim.clock import RealTimeClock
    from hil_sim.devices.can_node import VirtualCanNode, load_vehicle_db, vehicle_mapping
    epoch, root = float(sys.argv[1]), sys.argv[2]
    clock = RealTimeClock(epoch_s=epoch)
    bus = can.Bus(interface="edge_sim", channel="xproc", root=root)
    signals = lambda t: {"ax_mps2": 1.5, "ay_mps2": -0.5, "roll_rate_rads": 0.01, "yaw_rate_rads": 0.02,
                         "road_wheel_angle_rad": 0.05, "vx_mps": t}
    node = VirtualCanNode(bus, load_vehicle_db(), signals, clock, messages=["VAN_IMU", "VAN_CHASSIS"],
                          signal_map=vehicle_mapping("van"), start=False)
    print("ready", flush=True)
    node.start()
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline and "VAN_ESTIMATE" not in node.received:
        time.sleep(0.01)
        node.poll_received()
    node.stop()
    print(json.dumps(node.received.get("VAN_ESTIMATE", [None, None])[1]), flush=True)
    bus.shutdown()
    """
)


def test_round_trip_across_two_processes(can_root, db):
    clock = RealTimeClock(epoch_s=time.monotonic() - 30.0)  # the shared axis starts 30 s ago
    env = {**os.environ, "PYTHONPATH": REPO + os.pathsep + os.environ.get("PYTHONPATH", "")}
    child = subprocess.Popen([sys.executable, "-c", CHILD, repr(clock.epoch_s), can_root], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    bus = can.Bus(interface="edge_sim", channel="xproc", root=can_root)
    try:
        assert child.stdout.readline().strip() == "ready"
        src = CanSource(bus, db, vehicle_mapping("van"), clock=clock)
        deadline = time.monotonic() + 10.0
        while not src.fresh() and time.monotonic() < deadline:
            src.poll(timeout_s=0.05)
        assert src.fresh(), f"no frames from the child: {src.stats}"
        # vx carries the child's send time on the shared axis (about 30 s; with an epoch of its own
        # it would be near 0); the bound is loose so a loaded machine passes
        assert src.value("vx_mps").value > 29.0
        assert -0.006 <= clock.now() - src.value("vx_mps").value < 0.5  # VehicleSpeed resolves 0.01
        assert src.value("ax_mps2").value == pytest.approx(1.5)
        src.publish({"roll_rad": 0.0123, "sideslip_rad": -0.0045, "estimate_valid": 1})
        out, err = child.communicate(timeout=15)
        assert child.returncode == 0, err
        echoed = json.loads(out.strip().splitlines()[-1])
        assert echoed == {"RollAngle": pytest.approx(0.0123), "SideslipAngle": pytest.approx(-0.0045), "EstimateValid": 1}
    finally:
        if child.poll() is None:
            child.kill()
            child.communicate()
        bus.shutdown()


def test_health_names_the_stale_features(buses, db):
    clock = SimClock()
    src = CanSource(buses(), db, vehicle_mapping("van"), clock=clock)
    h = src.health()
    assert h["stale_features"] == list(vehicle_mapping("van").features) and not h["bus_off"]
