"""Driver modules import nothing optional at module level; contract tests on real hardware when present."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def test_driver_modules_import_only_numpy_and_stdlib():
    code = (
        "import sys, edge.drivers, edge.drivers.mpu6050, edge.drivers.can_source, edge.drivers.camera, edge.drivers.l298n\n"
        "bad = [m for m in ('cv2', 'can', 'cantools', 'gpiozero', 'smbus2', 'picamera2', 'torch', 'tensorflow', 'hil_sim') if m in sys.modules]\n"
        "print(','.join(bad))"
    )
    env = {**os.environ, "PYTHONPATH": REPO}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    assert out.stdout.strip() == ""


def test_lazy_exports_resolve():
    import edge.drivers as d

    assert d.MPU6050.__name__ == "MPU6050" and d.CanSource.__name__ == "CanSource"
    with pytest.raises(AttributeError):
        _ = d.NoSuchDriver


@pytest.mark.hardware
def test_hardware_can_interface_round_trip():
    if not os.path.exists("/sys/class/net/can0"):
        pytest.skip("no can0 interface here")
    from edge.drivers.can_source import CanSource, open_can_bus
    from hil_sim.devices.can_node import load_vehicle_db, vehicle_mapping

    bus = open_can_bus("socketcan", "can0", receive_own_messages=True)
    try:
        src = CanSource(bus, load_vehicle_db(), vehicle_mapping("van"))
        assert src.send("VAN_ESTIMATE", {"RollAngle": 0.01, "SideslipAngle": 0.0, "EstimateValid": 1, "SideslipSource": 0})
    finally:
        bus.shutdown()


@pytest.mark.hardware
def test_hardware_picamera2_frames():
    pytest.importorskip("picamera2")
    from edge.drivers.camera import Camera, Picamera2Source

    with Camera(Picamera2Source((128, 128), 60), period_s=1 / 60, threaded=True) as cam:
        frame = cam.wait_frame(timeout_s=3.0)
        assert frame.image.shape == (128, 128, 3) and frame.image.dtype == np.uint8


@pytest.mark.hardware
def test_hardware_l298n_pins_only_when_asked():
    # Driving real motors from a test run must be a deliberate choice: wheels off the ground.
    if os.environ.get("EDGE_HW_MOTORS") != "1" or not os.path.exists("/dev/gpiochip0"):
        pytest.skip("set EDGE_HW_MOTORS=1 on a Pi with the wheels lifted to run the motor test")
    from edge.drivers.l298n import L298N

    with L298N(5, 6, 12) as motor:
        motor.drive(0.3)
        motor.brake()
        assert motor.mode == "brake"
