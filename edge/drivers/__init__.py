"""Device drivers. Each takes its bus or pins; nothing opens hardware at import time and no optional
library is imported until a driver is constructed. Virtual stand-ins live in ``hil_sim.devices``.

=====================  ===============================================  =============================
driver                 takes                                            device-side factory
=====================  ===============================================  =============================
:class:`MPU6050`       an ``smbus2.SMBus``-like bus                      :func:`open_mpu6050`
:class:`CanSource`     a ``can.BusABC`` + a cantools database + mapping  :func:`open_can_bus`
:class:`Camera`        a :class:`FrameSource`                           :func:`open_camera`
:class:`L298N`         gpiozero pins (+ a pin factory)                   ``L298N(in1, in2, ena)``
=====================  ===============================================  =============================

Example::

    from edge.drivers import open_mpu6050
    imu = open_mpu6050(1, sample_rate_hz=200)
    sample = imu.read()
"""

from __future__ import annotations

from edge.lazy import lazy_exports

_EXPORTS = {
    "MPU6050": "edge.drivers.mpu6050",
    "ImuSample": "edge.drivers.mpu6050",
    "open_mpu6050": "edge.drivers.mpu6050",
    "CanSource": "edge.drivers.can_source",
    "SignalMapping": "edge.drivers.can_mapping",
    "load_mapping": "edge.drivers.can_mapping",
    "load_database": "edge.drivers.can_mapping",
    "open_can_bus": "edge.drivers.can_source",
    "Camera": "edge.drivers.camera",
    "Frame": "edge.drivers.camera",
    "FrameSource": "edge.drivers.camera_sources",
    "FileSource": "edge.drivers.camera_sources",
    "OpenCVSource": "edge.drivers.camera_sources",
    "Picamera2Source": "edge.drivers.camera_sources",
    "Preprocessor": "edge.drivers.camera",
    "open_camera": "edge.drivers.camera_sources",
    "L298N": "edge.drivers.l298n",
    "MotorPair": "edge.drivers.l298n",
    "WheelEncoder": "edge.drivers.l298n",
    "stop_on_signals": "edge.drivers.l298n",
    "stop_all": "edge.drivers.l298n",
}

__all__ = sorted(_EXPORTS)
__getattr__ = lazy_exports(__name__, _EXPORTS)
