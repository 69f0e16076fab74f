"""CanSource.health() and the bus-off restart hook, checked value by value (found by mutation testing:
``health()`` was read for its stale list only, and the restart hook was never called in a test)."""

from __future__ import annotations

import can
import numpy as np
import pytest

from edge.drivers.can_source import CanSource
from hil_sim.clock import SimClock
from hil_sim.devices.can_node import VirtualCanNode, load_vehicle_db, vehicle_mapping
from hil_sim.faults import Fault, FaultSchedule


@pytest.fixture(scope="module")
def db():
    return load_vehicle_db()


def test_health_counts_frames_and_every_kind_of_drop(buses, db):
    clock = SimClock()
    tx, rx = buses(), buses()
    src = CanSource(rx, db, vehicle_mapping("van"), clock=clock)
    imu, chassis = db.get_message_by_name("VAN_IMU"), db.get_message_by_name("VAN_CHASSIS")
    good = imu.encode({"AccelX": 1.0, "AccelY": 2.0, "RollRate": 0.1, "YawRate": 0.2})
    bad_speed = chassis.encode({"SteeringAngle": 0.1, "VehicleSpeed": 0.0, "AliveCounter": 1})
    bad_speed = bytes(bad_speed[:2]) + b"\xff\xff" + bytes(bad_speed[4:])  # 655.35 m/s: out of range
    for frame_id, data in ((imu.frame_id, good), (0x7FF, bytes(8)), (imu.frame_id, good[:5]),
                           (chassis.frame_id, bad_speed)):
        tx.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))
    clock.sleep(0.001)
    assert src.poll() == 4
    health = src.health()
    assert health == {
        "bus_off": False,
        "last_error": "",
        "stale_features": ["vx_mps"],  # the only feature without a good value yet
        "frames": 4,
        "dropped": 3,  # unknown id + short frame + out of range
    }


def test_the_restart_hook_gets_the_bus_in_bus_off_no_more_often_than_restart_after_s(buses, db):
    clock = SimClock()
    mapping = vehicle_mapping("van")
    ecu_bus, our_bus = buses(), buses()
    node = VirtualCanNode(ecu_bus, db, lambda t: {n: 0.0 for n in (*mapping.features, *mapping.targets)}, clock,
                          messages=["VAN_IMU", "VAN_CHASSIS"], signal_map=mapping,
                          faults=FaultSchedule([Fault("bus_off", onset_s=0.5, duration_s=0.3)]))
    restarts = []
    src = CanSource(our_bus, db, mapping, clock=clock, restart_after_s=0.1,
                    restart=lambda bus: restarts.append((clock.now(), bus)))
    src.start_periodic("VAN_ESTIMATE", {"RollAngle": 0.0, "SideslipAngle": 0.0, "EstimateValid": 1,
                                        "SideslipSource": 0})
    for _ in range(100):
        clock.sleep(0.01)
        src.poll()
        node.poll_received()
    assert src.stats.bus_off_events == 1 and not src.bus_off
    assert len(restarts) >= 2 and all(bus is our_bus for _, bus in restarts)
    times = [t for t, _ in restarts]
    assert all(np.diff(times) >= 0.1 - 1e-9)
    assert 0.5 < times[0] < 0.8 + 0.1


def test_error_frames_enter_and_end_bus_off_by_their_class_bits_and_every_event_is_counted(buses, db):
    from edge.drivers.can_source import CAN_ERR_BUSOFF, CAN_ERR_RESTARTED

    clock = SimClock()
    tx, rx = buses(), buses()
    src = CanSource(rx, db, vehicle_mapping("van"), clock=clock)

    def error_frame(err_class: int) -> None:
        tx.send(can.Message(arbitration_id=err_class, is_error_frame=True, data=bytes(8), is_extended_id=True))
        clock.sleep(0.001)
        src.poll()

    for cycle in (1, 2):
        error_frame(0x4)  # CAN_ERR_CRTL alone (controller problems): neither bus-off nor its end
        assert not src.bus_off
        error_frame(CAN_ERR_BUSOFF)
        assert src.bus_off and src.last_error.startswith("bus-off")
        error_frame(0x4)
        assert src.bus_off  # only a restart (or data) ends it
        error_frame(CAN_ERR_RESTARTED)
        assert not src.bus_off and "recovered" in src.last_error
        assert src.stats.bus_off_events == cycle and src.stats.recoveries == cycle
