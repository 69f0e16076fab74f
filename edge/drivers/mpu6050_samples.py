"""What the MPU-6050 driver (:mod:`edge.drivers.mpu6050`) returns: one decoded sample with its
validity and status, a batch drained from the FIFO, and the driver's counters.

Kept apart from the driver so the statuses a controller must understand are read in one place.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class ImuSample:
    """One decoded reading. ``valid`` is False for anything a controller must not use.

    ``status``: ``ok``; ``saturated`` (valid, but an axis sits at full scale); ``recovering`` (first
    sample after a bus error); ``stuck`` (the burst repeated bit for bit); ``bus_error`` (no data);
    ``reset`` (the configuration read back was not the driver's: the chip was reset or disturbed and has
    been re-initialised; NaN values); ``no_data`` (the accelerometer read exactly 0 on all axes: the
    chip is not sampling; NaN values); ``settling`` (within one sample period of a (re)configuration:
    the bytes may predate it; NaN values). ``error`` says why for an invalid sample.
    """

    t_s: float
    accel_mps2: np.ndarray
    gyro_rads: np.ndarray
    temp_c: float
    valid: bool
    status: str = "ok"
    seq: int = 0
    error: str = ""


@dataclass
class FifoBatch:
    """Samples drained from the FIFO, oldest first: ``accel_mps2`` and ``gyro_rads`` are (n, 3),
    ``t_s`` (n,) dates each by its place in the FIFO: the newest sample waiting (read or left for the
    next call) at the read time, each older one a sample period earlier; so a stamp is at most one
    sample period late. ``overflowed`` means samples were lost (the FIFO was reset and this batch is
    empty)."""

    t_s: np.ndarray
    accel_mps2: np.ndarray
    gyro_rads: np.ndarray
    overflowed: bool


@dataclass
class ImuStats:
    """Counters since construction."""

    reads: int = 0
    retries: int = 0
    failures: int = 0
    invalid: int = 0
    reinits: int = 0
    resets_detected: int = 0  # configuration read back not as written (silent reset, glitch, outage)
    config_checks: int = 0  # read-backs run by read(): periodic and on all-zero bursts
    fifo_overflows: int = 0
    extra: dict[str, int] = field(default_factory=dict)
