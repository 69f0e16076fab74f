"""The balancer's devices, handed in: the control role's motors, encoders and IMU, and the Pi camera.

These factories only build drivers on what they are given (a pin factory, an I2C bus, a clock); on a
device they default to the Pi's own, in HIL ``hil_sim.rigs.balancer`` hands in virtual ones.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from edge.apps.balancer.config import BalancerConfig
from edge.clock import Clock, MonotonicClock
from edge.lifecycle import close_quietly

__all__ = ["BalancerDevices", "open_control_devices", "PiCameraFactory"]


@dataclass
class BalancerDevices:
    """The control role's devices: a :class:`~edge.drivers.l298n.MotorPair`, two
    :class:`~edge.drivers.l298n.WheelEncoder` and, for ``imu``/``fusion``, an
    :class:`~edge.drivers.mpu6050.MPU6050`. ``close()`` coasts the motors first; safe twice."""

    motors: Any
    left_encoder: Any
    right_encoder: Any
    imu: Any = None

    def close(self) -> None:
        motors, self.motors = self.motors, None
        try:
            if motors is not None:
                motors.close()
        finally:
            sensors = (self.left_encoder, self.right_encoder, self.imu)
            self.left_encoder = self.right_encoder = self.imu = None
            close_quietly(*sensors)

    def __enter__(self) -> "BalancerDevices":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_control_devices(config: BalancerConfig, *, pin_factory: Any = None, bus: Any = None,
                         clock: Clock | None = None) -> BalancerDevices:
    """Build the motor, encoder and (if the estimator needs it) IMU drivers on the given pins and bus.

    ``pin_factory`` None is gpiozero's default (the Pi's pins); ``bus`` an ``smbus2.SMBus``-like bus,
    opened as ``smbus2.SMBus(1)`` when None and the estimator needs the IMU. Everything opened is
    closed again if a later device fails.
    """
    from edge.drivers.l298n import L298N, MotorPair, WheelEncoder

    clock = clock if clock is not None else MonotonicClock()
    p = config.pins
    opened: list[Any] = []
    try:
        left = L298N(*p.left_motor, pin_factory=pin_factory, deadband=config.deadband_duty, invert=p.invert_left,
                     clock=clock, name="left")
        opened.append(left)
        right = L298N(*p.right_motor, pin_factory=pin_factory, deadband=config.deadband_duty, invert=p.invert_right,
                      clock=clock, name="right")
        opened.append(right)
        enc_l = WheelEncoder(*p.left_encoder, ppr=config.encoder_ppr, invert=p.invert_left, pin_factory=pin_factory,
                             clock=clock)
        opened.append(enc_l)
        enc_r = WheelEncoder(*p.right_encoder, ppr=config.encoder_ppr, invert=p.invert_right,
                             pin_factory=pin_factory, clock=clock)
        opened.append(enc_r)
        imu = _open_imu(config, bus, clock) if config.estimator in ("imu", "fusion") else None
        return BalancerDevices(MotorPair(left, right), enc_l, enc_r, imu)
    except BaseException:
        close_quietly(*reversed(opened))
        raise


def _open_imu(config: BalancerConfig, bus: Any, clock: Clock) -> Any:
    """The MPU-6050 on ``bus``, or on I2C bus 1 opened here when ``bus`` is None."""
    from edge.drivers.mpu6050 import MPU6050, open_mpu6050

    if bus is None:
        return open_mpu6050(1, config.imu_address, clock=clock, dlpf_cfg=config.imu_dlpf_cfg,
                            sample_rate_hz=config.imu_sample_rate_hz)
    return MPU6050(bus, config.imu_address, clock=clock, dlpf_cfg=config.imu_dlpf_cfg,
                   sample_rate_hz=config.imu_sample_rate_hz)


@dataclass(frozen=True)
class PiCameraFactory:
    """Picklable: opens the real camera (``size_px`` square, ``fps``) in the inference process."""

    size_px: int
    fps: float

    def __call__(self, clock: Clock) -> Any:
        from edge.drivers.camera import open_camera

        return open_camera(size=(self.size_px, self.size_px), fps=self.fps, clock=clock)
