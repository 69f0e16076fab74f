"""Simulated time for lockstep HIL runs.

:class:`SimClock` satisfies :class:`edge.clock.Clock`. ``sleep_until(t)`` does not wait: it advances
simulated time to ``t``, firing every registered ticker (a plant step, a sensor sample) whose
period falls due on the way, in time order and, for equal times, in registration order. A control
loop driven by this clock therefore advances the plant exactly as far as each control period, is
deterministic, and runs as fast as the CPU allows.

Example::

    clock = SimClock()
    clock.add_ticker(0.001, plant.step)      # 1 kHz plant
    loop = FixedRateLoop(0.01, clock=clock)  # 100 Hz controller, lockstep with the plant

:class:`RealTimeClock` is the same ticker machinery paced by the wall clock, for runs where the plant
and the device code live in different processes (the plant process fires its tickers in real time;
the device process uses a RealTimeClock with the same ``epoch_s`` so both read one time axis).
"""

from __future__ import annotations

import heapq
import itertools
import time
from typing import Callable


class SimClock:
    """A deterministic simulated clock with periodic tickers.

    Times are integer nanoseconds internally so that 1000 steps of 1 ms land exactly on 1 s.
    ``now()`` returns float seconds like :class:`edge.clock.MonotonicClock`.
    """

    def __init__(self, start_s: float = 0.0):
        self._now_ns = _to_ns(start_s)
        self._heap: list[tuple[int, int, int, int, Callable[[float], None]]] = []
        self._order = itertools.count()
        self._handles = itertools.count()
        self._cancelled: set[int] = set()

    def now(self) -> float:
        return self._now_ns * 1e-9

    @property
    def now_ns(self) -> int:
        return self._now_ns

    def add_ticker(self, period_s: float, callback: Callable[[float], None], first_s: float | None = None) -> int:
        """Call ``callback(t_s)`` every ``period_s`` seconds of simulated time, first at ``first_s``
        (default: one period from now). Returns a handle for :meth:`remove_ticker`."""
        period_ns = _to_ns(period_s)
        if period_ns <= 0:
            raise ValueError(f"ticker period must be > 0 s, got {period_s}")
        first_ns = self._current_ns() + period_ns if first_s is None else _to_ns(first_s)
        handle = next(self._handles)
        heapq.heappush(self._heap, (first_ns, next(self._order), handle, period_ns, callback))
        return handle

    def remove_ticker(self, handle: int) -> None:
        self._cancelled.add(handle)

    def advance_to(self, t_s: float) -> None:
        """Advance simulated time to ``t_s``, firing due tickers (those due exactly at ``t_s`` included)."""
        target_ns = _to_ns(t_s)
        while self._heap and self._heap[0][0] <= target_ns:
            due_ns, _, handle, period_ns, callback = heapq.heappop(self._heap)
            if handle in self._cancelled:
                self._cancelled.discard(handle)
                continue
            self._wait_ns(due_ns)
            self._now_ns = max(self._now_ns, due_ns)
            heapq.heappush(self._heap, (due_ns + period_ns, next(self._order), handle, period_ns, callback))
            callback(due_ns * 1e-9)
        self._wait_ns(target_ns)
        self._now_ns = max(self._now_ns, target_ns)

    def _current_ns(self) -> int:
        return self._now_ns

    def _wait_ns(self, t_ns: int) -> None:
        """Hook: simulated time does not wait (RealTimeClock waits for the wall clock here)."""

    def sleep_until(self, deadline_s: float) -> None:
        self.advance_to(deadline_s)

    def sleep(self, duration_s: float) -> None:
        if duration_s < 0:
            raise ValueError(f"sleep duration must be >= 0 s, got {duration_s}")
        self.advance_to(self.now() + duration_s)

    def spend(self, duration_s: float) -> None:
        """Model computation time: advance the clock as if the caller had worked for ``duration_s``.
        Used to inject slow cycles (overruns) into a simulated loop."""
        self.sleep(duration_s)


class RealTimeClock(SimClock):
    """Tickers fired at their due times on the wall clock: ``now() = (monotonic() - epoch_s) * rate``.

    ``epoch_s`` is a ``time.monotonic()`` value (default: now). CLOCK_MONOTONIC is shared by every
    process on the machine, so a child process given the parent's ``epoch_s`` and ``rate`` reads the
    same time axis and can age the parent's timestamps. ``rate`` > 1 runs faster than real time.
    A ticker that falls behind fires late (never skipped), in order; ``lag_s`` is the worst lateness.

    Example::

        clock = RealTimeClock()
        clock.add_ticker(0.001, plant.step)
        child = multiprocessing.Process(target=device_main, args=(clock.epoch_s,))
    """

    def __init__(self, epoch_s: float | None = None, rate: float = 1.0, spin_s: float = 0.0003):
        if rate <= 0:
            raise ValueError(f"rate must be > 0, got {rate}")
        self.epoch_s = time.monotonic() if epoch_s is None else float(epoch_s)
        self.rate = float(rate)
        self.spin_s = float(spin_s)
        self.lag_s = 0.0
        super().__init__(start_s=0.0)
        self._now_ns = self._current_ns()

    def now(self) -> float:
        return (time.monotonic() - self.epoch_s) * self.rate

    @property
    def now_ns(self) -> int:
        return self._current_ns()

    def _current_ns(self) -> int:
        return _to_ns(self.now())

    def _wait_ns(self, t_ns: int) -> None:
        deadline_wall = self.epoch_s + t_ns * 1e-9 / self.rate
        remaining = deadline_wall - time.monotonic()
        if remaining > self.spin_s:
            time.sleep(remaining - self.spin_s)
        while time.monotonic() < deadline_wall:
            pass
        self.lag_s = max(self.lag_s, -remaining if remaining < 0 else 0.0)

    def spend(self, duration_s: float) -> None:
        """In real time, computation takes the time it takes: this only waits."""
        self.sleep(duration_s)


def _to_ns(t_s: float) -> int:
    return int(round(t_s * 1e9))
