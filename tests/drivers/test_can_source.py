"""CanSource against the virtual ECU over edge_sim: DBC round trip, stale flags, faults, bus-off,
robustness to bad frames, publishing, and a round trip across two processes."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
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


@pytest.fixture(scope="module")
def db():
    return load_vehicle_db()


def plant_signals(mapping: SignalMapping, rng_seed: int = 0):
    """A deterministic analytic plant: each feature a sine with its own phase, inside the DBC range."""
    names = list(mapping.features) + list(mapping.targets)
    phases = np.random.default_rng(rng_seed).uniform(0, 2 * np.pi, len(names))

    def signals(t: float) -> dict[str, float]:
        out = {}
        for name, ph in zip(names, phases, strict=True):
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
    """A constant 45 ms delay on every frame: stale until the first late frame arrives, then fresh (the
    frames keep their cadence), and the data's own age (its send time, in ax) shows the delay."""
    clock = SimClock()
    mapping = vehicle_mapping("van")
    faults = FaultSchedule([Fault("can_delay", onset_s=0.0, magnitude=0.045)])
    VirtualCanNode(buses(), db, lambda t: {**plant_signals(mapping)(t), "ax_mps2": t}, clock, messages=SENT["van"], signal_map=mapping, faults=faults)
    src = CanSource(buses(), db, mapping, clock=clock)
    seen = []
    for _ in range(50):
        clock.sleep(0.01)
        src.poll()
        seen.append((clock.now(), src.value("ax_mps2")))
    # The first frame is sent at 20 ms and arrives at 65 ms: until then ax was never received.
    before = [v for t, v in seen if t < 0.065]
    assert len(before) == 6 and all(v.stale and v.age_s == math.inf and math.isnan(v.value) for v in before)
    after = [(t, v) for t, v in seen if t > 0.065]
    for t, v in after:
        # the receiver stamps a frame on arrival: the value is fresh, received at the poll after it arrived...
        assert not v.stale and 0.0 <= v.age_s <= 0.02 + 1e-9 and v.t_s == pytest.approx(t - v.age_s)
        # ...while its content (ax carries its send time) lags the clock by the delay plus up to one cycle
        assert 0.045 - 1e-3 <= t - v.value <= 0.045 + 0.02 + 1e-3


def test_bus_off_is_reported_sends_held_and_recovery_counted(buses, db):
    clock = SimClock()
    mapping = vehicle_mapping("van")
    faults = FaultSchedule([Fault("bus_off", onset_s=0.5, duration_s=0.3)])
    ecu_bus = buses()
    node = VirtualCanNode(ecu_bus, db, plant_signals(mapping), clock, messages=SENT["van"], signal_map=mapping, faults=faults)
    src = CanSource(buses(), db, mapping, clock=clock, restart_after_s=0.1)
    src.start_periodic("VAN_ESTIMATE", {"RollAngle": 0.01, "SideslipAngle": -0.02, "EstimateValid": 1, "SideslipSource": 0})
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


# Wall-clock deadlines of the two-process test, scaled where everything runs slower (the emulated Pi
# lane sets EDGE_TEST_DEADLINE_SCALE): the bounds are for a hang, not a speed check.
DEADLINE_SCALE = float(os.environ.get("EDGE_TEST_DEADLINE_SCALE", "1"))

CHILD = textwrap.dedent(
    """
    import json, math, os, sys, time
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
    deadline = time.monotonic() + 10.0 * float(os.environ.get("EDGE_TEST_DEADLINE_SCALE", "1"))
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
        deadline = time.monotonic() + 10.0 * DEADLINE_SCALE
        while not src.fresh() and time.monotonic() < deadline:
            src.poll(timeout_s=0.05)
        assert src.fresh(), f"no frames from the child: {src.stats}"
        # vx carries the child's send time on the shared axis (about 30 s; with an epoch of its own
        # it would be near 0); the bound is loose so a loaded machine passes
        assert src.value("vx_mps").value > 29.0
        assert -0.006 <= clock.now() - src.value("vx_mps").value < 0.5  # VehicleSpeed resolves 0.01
        assert src.value("ax_mps2").value == pytest.approx(1.5)
        src.publish({"roll_rad": 0.0123, "sideslip_rad": -0.0045, "estimate_valid": 1})
        out, err = child.communicate(timeout=15 * DEADLINE_SCALE)
        assert child.returncode == 0, err
        echoed = json.loads(out.strip().splitlines()[-1])
        assert echoed == {"RollAngle": pytest.approx(0.0123), "SideslipAngle": pytest.approx(-0.0045), "EstimateValid": 1, "SideslipSource": 0}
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


# ---- multiplexed messages (issue 13 item 6) ----------------------------------------------------------
MUX_DBC = """VERSION ""

NS_ :

BS_:

BU_: ECU

BO_ 256 MUXED: 8 ECU
 SG_ Page M : 0|8@1+ (1,0) [0|255] "" ECU
 SG_ Speed m0 : 8|16@1+ (0.01,0) [0|300] "m/s" ECU
 SG_ Temp m1 : 8|16@1+ (0.1,-40) [-40|200] "degC" ECU
 SG_ Always : 24|8@1+ (1,0) [0|255] "" ECU

BA_DEF_ BO_ "GenMsgCycleTime" INT 0 10000;
BA_DEF_DEF_ "GenMsgCycleTime" 0;
BA_ "GenMsgCycleTime" BO_ 256 10;
"""


@pytest.fixture(scope="module")
def mux_db():
    import cantools

    return cantools.database.load_string(MUX_DBC, database_format="dbc")


MUX_MAPPING = SignalMapping({"speed_mps": "MUXED.Speed", "temp_c": "MUXED.Temp", "always": "MUXED.Always"})


def test_a_multiplexed_signal_is_updated_only_by_frames_of_its_mux_value(mux_db):
    clock = SimClock()
    message = mux_db.get_message_by_name("MUXED")
    with can.Bus(interface="virtual", channel="mux1") as tx, can.Bus(interface="virtual", channel="mux1") as rx:
        src = CanSource(rx, mux_db, MUX_MAPPING, clock=clock)
        tx.send(can.Message(arbitration_id=256, is_extended_id=False, data=message.encode({"Page": 0, "Speed": 12.5, "Always": 3}, strict=True)))
        assert src.poll() == 1
        assert src.value("speed_mps").value == pytest.approx(12.5) and src.value("always").value == 3
        assert math.isnan(src.value("temp_c").value) and src.value("temp_c").stale  # page 1 never came
        clock.sleep(0.005)
        tx.send(can.Message(arbitration_id=256, is_extended_id=False, data=message.encode({"Page": 1, "Temp": 25.0, "Always": 4}, strict=True)))
        assert src.poll() == 1
        assert src.value("temp_c").value == pytest.approx(25.0) and src.value("temp_c").t_s == pytest.approx(0.005)
        # the page-1 frame carries no Speed: it neither changes nor refreshes it
        assert src.value("speed_mps").value == pytest.approx(12.5) and src.value("speed_mps").t_s == 0.0
        assert src.value("always").value == 4 and src.value("always").t_s == pytest.approx(0.005)
        tx.send(can.Message(arbitration_id=256, is_extended_id=False, data=bytes([7]) + bytes(7)))  # no page 7
        assert src.poll() == 1 and src.stats.decode_errors == 1 and src.stats.decoded == 2


def test_a_multiplexed_signal_goes_stale_after_its_pages_rotation_not_the_frame_period(mux_db):
    with can.Bus(interface="virtual", channel="mux2") as bus:
        src = CanSource(bus, mux_db, MUX_MAPPING, clock=SimClock())
    # 3 cycles of 10 ms; a page-carried signal arrives once per rotation through the 2 pages
    assert dict(zip(src.feature_names, src.stale_after_s, strict=True)) == {"speed_mps": 0.06, "temp_c": 0.06, "always": pytest.approx(0.03)}


def test_a_mapping_naming_a_missing_multiplexed_signal_fails_at_start_up(mux_db):
    with can.Bus(interface="virtual", channel="mux3") as bus, pytest.raises(EdgeValueError) as info:
        CanSource(bus, mux_db, SignalMapping({"x": "MUXED.Pressure"}))
    assert "no signal 'Pressure'" in str(info.value) and "Speed" in str(info.value) and "Temp" in str(info.value)


def test_sending_a_multiplexed_message_needs_only_its_pages_signals(mux_db):
    with can.Bus(interface="virtual", channel="mux4") as tx, can.Bus(interface="virtual", channel="mux4") as rx:
        src = CanSource(tx, mux_db, clock=SimClock())
        assert src.send("MUXED", {"Page": 1, "Temp": 20.0, "Always": 1})
        assert mux_db.decode_message(256, rx.recv(1.0).data, decode_choices=False) == {"Page": 1, "Temp": 20.0, "Always": 1}
        with pytest.raises(EdgeValueError) as info:
            src.send("MUXED", {"Temp": 20.0, "Always": 1})
        assert "multiplexer" in str(info.value) and "Page" in str(info.value)
        for page in (2, -1, 0.5, "0"):  # pages the DBC does not define (-1 would clip to page 0 unasked)
            with pytest.raises(EdgeValueError) as info:
                src.send("MUXED", {"Page": page, "Speed": 1.0, "Temp": 20.0, "Always": 1})
            assert "must be one of [0, 1]" in str(info.value) and repr(page) in str(info.value)
        with pytest.raises(EdgeValueError) as info:
            src.send("MUXED", {"Page": 0, "Temp": 20.0, "Always": 1})  # page 0 carries Speed, not Temp
        assert "Speed" in str(info.value)


# ---- values that cannot be sent (item 7) ------------------------------------------------------------
@pytest.mark.parametrize("bad", [float("nan"), "fast", float("inf"), None])
def test_send_and_publish_refuse_a_value_that_is_not_a_finite_number(bad, db):
    with can.Bus(interface="virtual", channel="nan") as tx, can.Bus(interface="virtual", channel="nan") as rx:
        src = CanSource(tx, db, vehicle_mapping("van"), clock=SimClock())
        with pytest.raises(EdgeValueError) as info:
            src.send("VAN_ESTIMATE", {"RollAngle": bad, "SideslipAngle": 0.0, "EstimateValid": 1, "SideslipSource": 0})
        assert "VAN_ESTIMATE.RollAngle" in str(info.value) and repr(bad) in str(info.value)
        with pytest.raises(EdgeValueError) as info:
            src.publish({"roll_rad": 0.1, "sideslip_rad": bad})
        assert "VAN_ESTIMATE.SideslipAngle" in str(info.value) and repr(bad) in str(info.value)
        assert rx.recv(0.01) is None  # nothing half-sent
        assert src.send("VAN_ESTIMATE", {"RollAngle": 5.0, "SideslipAngle": -5.0, "EstimateValid": 1, "SideslipSource": 0})  # finite: clipped
        decoded = db.decode_message(800, rx.recv(1.0).data, decode_choices=False)
        assert decoded["RollAngle"] == pytest.approx(1.0) and decoded["SideslipAngle"] == pytest.approx(-1.0)


def test_a_periodic_send_of_a_bad_value_is_counted_and_poll_goes_on(db):
    clock = SimClock()
    with can.Bus(interface="virtual", channel="nanp") as tx, can.Bus(interface="virtual", channel="nanp") as rx:
        src = CanSource(tx, db, vehicle_mapping("van"), clock=clock)
        estimate = {"RollAngle": float("nan"), "SideslipAngle": 0.0, "EstimateValid": 1, "SideslipSource": 0}
        src.start_periodic("VAN_ESTIMATE", lambda: estimate, period_s=0.01)
        src.poll()
        assert src.stats.refused_sends == 1 and "RollAngle" in src.last_error and rx.recv(0.01) is None
        estimate["RollAngle"] = 0.25
        clock.sleep(0.01)
        src.poll()
        assert src.stats.sent == 1 and db.decode_message(800, rx.recv(1.0).data)["RollAngle"] == pytest.approx(0.25)


# ---- a backlog bounded by time (item 8) -------------------------------------------------------------
class SlowBus:
    """A bus whose every received frame costs ``cost_s`` of the (simulated) clock: a backlog at a
    known price per frame, no wall clock involved."""

    def __init__(self, bus, clock, cost_s):
        self.bus, self.clock, self.cost_s = bus, clock, cost_s

    def recv(self, timeout=None):
        msg = self.bus.recv(timeout)
        if msg is not None:
            self.clock.spend(self.cost_s)
        return msg

    def send(self, msg, timeout=None):
        self.bus.send(msg, timeout)


def send_imu_frames(tx, db, n):
    """``n`` VAN_IMU frames on ``tx``: a backlog for the receiver."""
    imu = db.get_message_by_name("VAN_IMU")
    data = imu.encode({"AccelX": 1.0, "AccelY": 2.0, "RollRate": 0.1, "YawRate": 0.2})
    for _ in range(n):
        tx.send(can.Message(arbitration_id=imu.frame_id, data=data, is_extended_id=False))


def test_a_backlog_is_drained_within_the_time_budget_per_poll_and_deferrals_counted(db):
    clock = SimClock()
    with can.Bus(interface="virtual", channel="backlog") as tx, can.Bus(interface="virtual", channel="backlog") as rx:
        src = CanSource(SlowBus(rx, clock, 0.0007), db, vehicle_mapping("van"), clock=clock, max_poll_s=0.002)
        send_imu_frames(tx, db, 498)
        counts = []
        while (n := src.poll()) > 0:
            counts.append(n)
        # 0.7 ms a frame from the first, 2 ms a poll: the 4th frame crosses the budget (2.1 ms) and ends it
        assert counts == [4] * 124 + [2] and src.stats.decoded == 498
        assert src.stats.deferred_polls == 124  # every poll but the last (498 = 4 × 124 + 2) left frames waiting
    assert CanSource.DEFAULT_MAX_POLL_S <= 0.003  # well under a 10 ms control period


def test_the_frame_cap_also_defers_and_periodic_sends_still_go_out(db):
    clock = SimClock()
    with can.Bus(interface="virtual", channel="cap") as tx, can.Bus(interface="virtual", channel="cap") as rx:
        src = CanSource(SlowBus(rx, clock, 0.001), db, vehicle_mapping("van"), clock=clock, max_poll_s=0.002)
        src.start_periodic("VAN_ESTIMATE", {"RollAngle": 0.0, "SideslipAngle": 0.0, "EstimateValid": 1, "SideslipSource": 0}, period_s=0.01)
        send_imu_frames(tx, db, 20)
        assert src.poll(max_frames=2) == 2 and src.stats.deferred_polls == 1
        assert src.stats.sent == 1  # the periodic estimate is not starved by the backlog
        assert src.poll() == 3 and src.stats.deferred_polls == 2  # 1 ms a frame: the budget stops it


# ---- the stale mask's threshold (item 20) -----------------------------------------------------------
def test_the_features_stale_mask_flips_exactly_at_each_signals_limit(db):
    clock = SimClock()
    imu, fs_accel = db.get_message_by_name("VAN_IMU"), db.get_message_by_name("FS_IMU_ACCEL")
    mapping = SignalMapping({"van_ax": "VAN_IMU.AccelX", "fs_ax": "FS_IMU_ACCEL.AccelX", "van_ay": "VAN_IMU.AccelY"})
    with can.Bus(interface="virtual", channel="mask") as tx, can.Bus(interface="virtual", channel="mask") as rx:
        src = CanSource(rx, db, mapping, clock=clock)
        tx.send(can.Message(arbitration_id=imu.frame_id, data=imu.encode({"AccelX": 1.0, "AccelY": 2.0, "RollRate": 0.1, "YawRate": 0.2}), is_extended_id=False))
        tx.send(can.Message(arbitration_id=fs_accel.frame_id, data=fs_accel.encode({"AccelX": 1.0, "AccelY": 2.0, "AccelZ": 9.8}), is_extended_id=False))
        src.poll()
        limits = [0.06, 0.03, 0.06]  # 3 cycles of VAN_IMU (20 ms) and FS_IMU_ACCEL (10 ms)
        for age_s in sorted({lim * k for lim in limits for k in (0.999, 1.001, 1.5)}):
            clock.advance_to(age_s)
            _, stale = src.features()
            expected = [age_s > limit for limit in limits]
            assert list(stale) == expected, f"age {age_s * 1e3:.2f} ms"
            assert [src.value(f).stale for f in src.feature_names] == expected
            assert src.fresh() == (not any(expected))
