"""Time sources. Everything that waits or timestamps takes a clock object instead of calling ``time``.

On a device the clock is :class:`MonotonicClock` (CLOCK_MONOTONIC, which every process on the machine
shares, so a timestamp written by one process can be aged by another). In lockstep HIL it is
``hil_sim.clock.SimClock``, whose ``sleep_until`` advances simulated time and steps the plants, so a
closed loop runs faster than real time and gives the same result twice.

Example::

    clock = MonotonicClock()
    t0 = clock.now()
    clock.sleep_until(t0 + 0.010)   # 10 ms later, sleeping most of it and spinning the last 0.3 ms
"""

from __future__ import annotations

import time
from typing import Protocol, runtime_checkable


@runtime_checkable
class Clock(Protocol):
    """What edge needs from a clock. Times are seconds on a monotonic axis (float)."""

    def now(self) -> float:
        """Current time in seconds."""

    def sleep_until(self, deadline_s: float) -> None:
        """Return at (or as soon as possible after) ``deadline_s``."""

    def sleep(self, duration_s: float) -> None:
        """Wait ``duration_s`` seconds."""


class MonotonicClock:
    """The device clock: ``time.monotonic`` with a sleep-then-spin wait for precise deadlines.

    ``spin_s`` is the last part of every wait that is spent polling instead of sleeping, because
    the kernel's sleep overshoots by tens to hundreds of microseconds (more on a loaded Pi).
    """

    def __init__(self, spin_s: float = 0.0003):
        if spin_s < 0:
            raise ValueError(f"spin_s must be >= 0, got {spin_s}")
        self.spin_s = float(spin_s)

    #: ``time.monotonic`` itself, not a wrapper: a control loop or a slot reader polls it every cycle.
    now = staticmethod(time.monotonic)

    def sleep_until(self, deadline_s: float) -> None:
        remaining = deadline_s - time.monotonic()
        if remaining > self.spin_s:
            time.sleep(remaining - self.spin_s)
        while time.monotonic() < deadline_s:
            pass

    def sleep(self, duration_s: float) -> None:
        self.sleep_until(time.monotonic() + duration_s)
