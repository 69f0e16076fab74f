"""Virtual devices that stand in for the hardware at the libraries' own interfaces, fed by a plant.

The drivers in :mod:`edge.drivers` run unmodified against these. Each virtual device emulates the wire
(I2C registers, CAN frames, GPIO pin levels, camera frames), takes its time from a clock object
(:class:`hil_sim.clock.SimClock` in lockstep runs) and its faults from one
:class:`hil_sim.faults.FaultSchedule`.

Interfaces to the plants (``hil_sim.plants``) — small callables, so a plant never imports a device:

- **MPU-6050** (:class:`VirtualMPU6050` on a :class:`VirtualSMBus`):
  ``truth(t_s) -> (specific_force_mps2: ndarray (3,), angular_rate_rads: ndarray (3,))`` in the
  sensor's frame (or the body frame with ``mounting=`` the driver's ``orientation``). Specific force is
  acceleration minus gravity: a level chip at rest reads (0, 0, +9.81); :func:`specific_force` computes
  it from a world-frame acceleration and the body's attitude. Temperature is a constant or a callable
  of ``t_s``.
- **L298N + motors** (:class:`L298NBridge`): reads the mock pin levels (IN1, IN2, ENA duty) that
  gpiozero drives and calls ``on_voltage(side: str, volts: float)`` with the signed mean terminal
  voltage ``duty × (supply_v − drop_v)``; brake gives 0 V (terminals shorted), coast gives 0 V and
  ``bridge.mode(side) == "coast"`` (open circuit: a plant that models it stops the current).
  :class:`QuadratureEncoder` takes ``wheel_angle_rad() -> float`` and drives the A/B mock pins through
  the quadrature sequence, ``ppr`` cycles per wheel revolution (1050 on the robot), so gpiozero's
  ``RotaryEncoder`` counts them.
- **Camera** (:class:`VirtualCamera`): ``pose(t_s) -> float`` lean (pitch) angle in rad, or a dict with
  ``angle_rad`` and optionally ``shift_px`` / ``yaw_shift``. :func:`render` is the same renderer as a
  pure function for dataset generation.
- **CAN** (:class:`VirtualCanNode` on any ``can.BusABC``, e.g. ``can.Bus(interface="edge_sim")``):
  ``signals(t_s) -> dict[str, float]`` keyed by DBC signal name (``"Signal"`` or ``"MESSAGE.Signal"``);
  each message is encoded with the same DBC the driver decodes and sent at its cycle time.

Example::

    clock = SimClock()
    bus = VirtualSMBus({0x68: VirtualMPU6050(plant.imu_truth, clock)})
    imu = MPU6050(bus, clock=clock)
"""

from __future__ import annotations

from edge.lazy import lazy_exports

_EXPORTS = {
    "VirtualSMBus": "hil_sim.devices.i2c",
    "VirtualMPU6050": "hil_sim.devices.i2c",
    "specific_force": "hil_sim.devices.i2c",
    "EdgeSimBus": "hil_sim.devices.can_bus",
    "VirtualCanNode": "hil_sim.devices.can_node",
    "load_vehicle_db": "hil_sim.devices.can_node",
    "vehicle_mapping": "hil_sim.devices.can_node",
    "VirtualCamera": "hil_sim.devices.camera",
    "render": "hil_sim.devices.camera",
    "Augment": "hil_sim.devices.camera",
    "mock_pin_factory": "hil_sim.devices.gpio",
    "PinEventLog": "hil_sim.devices.gpio",
    "L298NBridge": "hil_sim.devices.gpio",
    "QuadratureEncoder": "hil_sim.devices.gpio",
}

__all__ = sorted(_EXPORTS)
# Lazy: importing hil_sim.devices must not pull in OpenCV, python-can or gpiozero.
__getattr__ = lazy_exports(__name__, _EXPORTS)
