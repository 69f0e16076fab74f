"""One fault-injection API for every virtual device: a fault has a kind, an onset, a duration, an
optional target and a magnitude; a :class:`FaultSchedule` answers "which faults of this kind are
active now?" and owns the seeded random generator that probabilistic faults draw from, so a run with
faults is as repeatable as one without.

Kinds, what the virtual device does, and what the driver is documented to do about it:

================  =========================================================  =====================================================
kind              virtual device (magnitude)                                   driver behaviour
================  =========================================================  =====================================================
sensor_off        I2C: the chip NACKs every transfer (OSError EREMOTEIO)      MPU6050 retries, raises OperationError; next sample
                                                                             after recovery is ``recovering`` (invalid)
stuck             I2C: data registers stop updating                            MPU6050 marks samples ``stuck`` after ``stuck_after``
noise_burst       I2C: sensor noise × magnitude                                passed on (valid); saturation flagged if it clips
bias_drift        I2C: gyro bias grows by magnitude rad/s per second           passed on; ``calibrate_gyro()`` at rest removes it
i2c_error_rate    I2C: each transfer fails with probability magnitude (EIO)    retried; counted in ``stats.retries``/``failures``
brown_out         I2C: at onset the chip resets to power-on state (asleep,     MPU6050 finds it (zero data, config read back),
                  config 0, data 0), no transfer failing; acts once            marks the sample ``reset``, re-initialises
can_frame_loss    CAN: each frame dropped with probability magnitude           CanSource flags the signals stale
can_delay         CAN: frames held back magnitude seconds                      values arrive late; their age shows it
bus_off           CAN: error frame BUSOFF at onset, RESTARTED at the end,      CanSource reports ``bus_off``, holds sends, counts the
                  no data frames in between; senders get CanOperationError     recovery when the bus restarts
camera_freeze     camera: no new frame (the last one repeats, same timestamp)  Camera marks frames ``frozen`` after N periods
black_frames      camera: frames are black (sensor noise only)                 Camera marks frames ``black`` (invalid)
camera_corrupt    camera: truncated buffers (wrong shape)                      Camera marks frames ``corrupt`` (invalid)
================  =========================================================  =====================================================

Example::

    faults = FaultSchedule([Fault("sensor_off", onset_s=1.0, duration_s=0.2, target="imu")], seed=7)
    chip = VirtualMPU6050(truth, clock, faults=faults, name="imu")
    faults.active("sensor_off", clock.now(), "imu")   # -> [] before 1.0 s, [the fault] during
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable

import numpy as np

from edge.errors import EdgeValueError

FAULT_KINDS = (
    "sensor_off",
    "stuck",
    "noise_burst",
    "bias_drift",
    "i2c_error_rate",
    "brown_out",
    "can_frame_loss",
    "can_delay",
    "bus_off",
    "camera_freeze",
    "black_frames",
    "camera_corrupt",
)


#: The device each kind acts on (a rig's devices decide which kinds apply to its app).
DEVICE_OF_KIND = {
    "sensor_off": "imu", "stuck": "imu", "noise_burst": "imu", "bias_drift": "imu", "i2c_error_rate": "imu",
    "brown_out": "imu", "can_frame_loss": "can", "can_delay": "can", "bus_off": "can",
    "camera_freeze": "camera", "black_frames": "camera", "camera_corrupt": "camera",
}


@dataclass(frozen=True)
class Fault:
    """A fault active on [onset_s, onset_s + duration_s) of simulated time.

    ``target`` names a device (``"imu"``, ``"can"``, ``"camera"``) or a CAN message; ``None``
    matches every target. ``magnitude`` means what the kind's row in the module table says.
    """

    kind: str
    onset_s: float
    duration_s: float = math.inf
    target: str | None = None
    magnitude: float = 1.0

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise EdgeValueError(f"fault kind must be one of {', '.join(FAULT_KINDS)}; got {self.kind!r}")
        if self.duration_s < 0:
            raise EdgeValueError(f"fault duration_s must be >= 0, got {self.duration_s}")

    @property
    def end_s(self) -> float:
        return self.onset_s + self.duration_s

    def active(self, t_s: float) -> bool:
        return self.onset_s <= t_s < self.end_s

    def matches(self, target: str | tuple[str, ...] | None) -> bool:
        """True for a fault without target, a query without target, or a target among ``target``."""
        if self.target is None or target is None:
            return True
        return self.target in target if isinstance(target, tuple) else self.target == target


class FaultSchedule:
    """The faults of one run and the random generator they draw from."""

    def __init__(self, faults: Iterable[Fault] = (), seed: int = 0):
        self.faults = list(faults)
        self.rng = np.random.default_rng(seed)

    def add(self, fault: Fault) -> Fault:
        self.faults.append(fault)
        return fault

    def active(self, kind: str, t_s: float, target: str | tuple[str, ...] | None = None) -> list[Fault]:
        """The faults of ``kind`` active at ``t_s`` for ``target`` (a name or a tuple of names)."""
        return [f for f in self.faults if f.kind == kind and f.active(t_s) and f.matches(target)]

    def onsets_between(
        self, kind: str, after_s: float, until_s: float, target: str | tuple[str, ...] | None = None
    ) -> list[Fault]:
        """The faults of ``kind`` whose onset lies in (``after_s``, ``until_s``]: for event faults
        (``brown_out``) that act once at their onset, whatever their duration."""
        return [f for f in self.faults if f.kind == kind and after_s < f.onset_s <= until_s and f.matches(target)]

    def is_active(self, kind: str, t_s: float, target: str | tuple[str, ...] | None = None) -> bool:
        return bool(self.active(kind, t_s, target))

    def magnitude(self, kind: str, t_s: float, target: str | tuple[str, ...] | None = None, default: float = 0.0) -> float:
        """The largest magnitude of the active faults of ``kind``, or ``default`` when none is active."""
        active = self.active(kind, t_s, target)
        return max(f.magnitude for f in active) if active else default

    def chance(self, kind: str, t_s: float, target: str | tuple[str, ...] | None = None) -> bool:
        """Draw once: True with the probability given by the active faults' magnitude (0 when none)."""
        p = self.magnitude(kind, t_s, target)
        return p > 0 and (p >= 1 or self.rng.random() < p)



def parse_fault(text: str, targets: dict[str, str | None]) -> Fault:
    """The ``--fault KIND:ONSET_S:DURATION_S[:MAGNITUDE[:TARGET]]`` option of ``edge run APP --sim``.
    ``targets``: device (:data:`DEVICE_OF_KIND`'s values, or a kind itself) → the default target
    the app's rig gives it; a kind whose device the app does not have is refused."""
    parts = text.split(":")
    try:
        kind, onset, duration = parts[0], float(parts[1]), float(parts[2])
        magnitude = float(parts[3]) if len(parts) > 3 and parts[3] else 1.0
    except (ValueError, IndexError):
        raise EdgeValueError(f"--fault: expected KIND:ONSET_S:DURATION_S[:MAGNITUDE[:TARGET]] like "
                             f"can_frame_loss:2:0.5:1, got {text!r}") from None
    if kind not in FAULT_KINDS:
        raise EdgeValueError(f"--fault: the kind must be one of {', '.join(FAULT_KINDS)}; got {kind!r}")
    device = kind if kind in targets else DEVICE_OF_KIND[kind]
    if device not in targets:
        raise EdgeValueError(f"--fault: {kind} acts on the {DEVICE_OF_KIND[kind]}, which this app's rig does not "
                             f"have (its devices: {', '.join(sorted(targets))}); pick a kind of those")
    target = parts[4] if len(parts) > 4 and parts[4] else targets[device]
    return Fault(kind, onset, duration, target=target, magnitude=magnitude)


def fault_schedule(options: Iterable[str] | None, targets: dict[str, str | None], seed: int,
                   extra: Iterable[Fault] = ()) -> FaultSchedule:
    """A FaultSchedule seeded ``seed`` of the ``--fault`` options (:func:`parse_fault`) plus ``extra``."""
    return FaultSchedule([*extra, *(parse_fault(o, targets) for o in options or ())], seed=seed)
