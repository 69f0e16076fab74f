"""The fixed-rate control loop: absolute deadlines, overrun policy, live statistics, safe exit.

Cycle ``k`` is due at ``t0 + k * period_s`` (absolute deadlines, kept in integer nanoseconds, so
timing error never accumulates into drift). The wait is the clock's ``sleep_until``: on a device
:class:`edge.clock.MonotonicClock` sleeps most of it and spins the last fraction of a millisecond; in
HIL :class:`hil_sim.clock.SimClock` advances simulated time and steps the plant in lockstep.

A cycle *overruns* when its step ends after the next deadline. Policy ``"skip"`` (as ros2_control's
node does) drops every deadline already passed and resumes on the original grid; ``"catch_up"``
runs the late cycles back to back until the loop is on time again. Either way it is counted.

Whatever ends the loop (its cycle/duration budget, :meth:`FixedRateLoop.stop` from another thread,
SIGINT/SIGTERM, an exception in the step) the ``safe_action`` (e.g. ``motor.brake``) runs once, last.

Example::

    loop = FixedRateLoop(0.01, step=control_step, safe_action=motor.stop)   # 100 Hz
    stats = loop.run(duration_s=30)        # blocks; Ctrl-C stops it cleanly
    print(stats)                           # cycles, overruns, period error p50/p99, exec time...
"""

from __future__ import annotations

import logging
import math
import signal
import threading
from dataclasses import dataclass
from typing import Callable, NamedTuple

import numpy as np

from edge.clock import Clock, MonotonicClock
from edge.control.realtime import RealtimeOptions, RealtimeReport, apply_realtime
from edge.errors import EdgeTimeoutError, EdgeValueError, OperationError

__all__ = ["FixedRateLoop", "Tick", "LoopStats", "OVERRUN_POLICIES"]

log = logging.getLogger("edge.control")

OVERRUN_POLICIES = ("skip", "catch_up")


def _ns(t_s: float) -> int:
    return int(round(t_s * 1e9))


class Tick(NamedTuple):
    """What a step is told about its cycle. Times in clock seconds.

    ``index``: the deadline number (``t0 + index * period_s``; skipped deadlines are counted too).
    ``deadline_s``: when the cycle was due; ``start_s``: when it started (>= deadline).
    ``dt_s``: time since the previous executed cycle started (``period_s`` for the first) — the dt
    to integrate a PID with. ``missed``: deadlines skipped just before this cycle.
    """

    index: int
    deadline_s: float
    start_s: float
    dt_s: float
    missed: int
    period_s: float


@dataclass(frozen=True)
class LoopStats:
    """Statistics of a loop run, live (:meth:`FixedRateLoop.stats`) or final (returned by ``run``).

    Counts are exact over the whole run; percentiles cover the last ``history`` cycles.
    ``period_error``: ``|start_k − start_(k−1) − Δindex·period|`` (a skip is an overrun, not a period
    error). ``lateness``: start − deadline. ``exec``: step duration. ``drift_s``: lateness of the last
    cycle, i.e. how far the loop's cycle count lags ``elapsed / period``; it does not grow with run
    length on an absolute-deadline loop.
    """

    period_s: float
    cycles: int
    overruns: int
    missed_cycles: int
    elapsed_s: float
    drift_s: float
    period_error_p50_s: float
    period_error_p99_s: float
    period_error_max_s: float
    lateness_p50_s: float
    lateness_p99_s: float
    exec_mean_s: float
    exec_p50_s: float
    exec_p99_s: float
    exec_max_s: float
    overrun_policy: str
    stop_reason: str
    realtime: str

    def __str__(self) -> str:
        us = 1e6
        return (
            f"{self.cycles} cycles at {1 / self.period_s:.6g} Hz in {self.elapsed_s:.3f} s; "
            f"overruns {self.overruns}, missed {self.missed_cycles} ({self.overrun_policy}); "
            f"period error p50 {self.period_error_p50_s * us:.1f} us p99 {self.period_error_p99_s * us:.1f} us "
            f"max {self.period_error_max_s * us:.1f} us; exec mean {self.exec_mean_s * us:.1f} us "
            f"p99 {self.exec_p99_s * us:.1f} us max {self.exec_max_s * us:.1f} us; drift {self.drift_s * us:.1f} us; "
            f"stopped: {self.stop_reason}; real-time: {self.realtime}"
        )


class FixedRateLoop:
    """Runs ``step(tick)`` every ``period_s`` seconds of ``clock`` time.

    ``overrun_policy``: ``"skip"`` or ``"catch_up"`` (see module docs). ``safe_action``: a
    no-argument callable run on every exit (stop the motors). ``realtime``: a
    :class:`~edge.control.realtime.RealtimeOptions`, applied in the loop's thread at start and undone
    at the end; what the system refuses is said once, not raised. ``history``: how many recent cycles
    the percentiles cover.

    Threads: :meth:`run` blocks in the calling thread (and, if that is the main thread, turns SIGINT
    and SIGTERM into a clean stop). :meth:`start` runs it in a background thread; :meth:`stop` from
    any other thread requests the stop and joins with a deadline, re-raising the step's exception.
    A stop request is honoured at the next cycle boundary (within one period).

    Example::

        loop = FixedRateLoop(0.001, clock=sim_clock)
        stats = loop.run(lambda tick: controller(tick.dt_s), cycles=1000)
        assert stats.drift_s == 0.0
    """

    def __init__(
        self,
        period_s: float,
        step: Callable[[Tick], object] | None = None,
        *,
        clock: Clock | None = None,
        overrun_policy: str = "skip",
        safe_action: Callable[[], object] | None = None,
        realtime: RealtimeOptions | None = None,
        history: int = 20_000,
        name: str = "control-loop",
    ):
        if not (isinstance(period_s, (int, float)) and math.isfinite(period_s) and period_s > 0):
            raise EdgeValueError(f"period_s must be a finite number > 0 (seconds), got {period_s!r}")
        if overrun_policy not in OVERRUN_POLICIES:
            raise EdgeValueError(f"overrun_policy must be one of {OVERRUN_POLICIES}, got {overrun_policy!r}")
        if history < 1:
            raise EdgeValueError(f"history must be >= 1 cycle, got {history}")
        self.period_s = float(period_s)
        self._period_ns = _ns(period_s)
        if self._period_ns <= 0:
            raise EdgeValueError(f"period_s must be at least 1 ns, got {period_s!r}")
        self.step = step
        self.clock: Clock = clock if clock is not None else MonotonicClock()
        self.overrun_policy = overrun_policy
        self.safe_action = safe_action
        self.realtime = realtime
        self.name = name
        self._history = int(history)
        self._stop = threading.Event()
        self._run_lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self._stop_reason = "not started"
        self._realtime_report = RealtimeReport()
        self._reset_stats()

    # -- statistics -----------------------------------------------------------------------------

    def _reset_stats(self) -> None:
        n = self._history
        self._lateness = np.zeros(n)
        self._period_err = np.zeros(n)
        self._exec = np.zeros(n)
        self._n = 0  # cycles executed
        self._n_period = 0  # period-error samples (cycles after the first)
        self._overruns = 0
        self._missed = 0
        self._exec_sum_ns = 0
        self._exec_max_ns = 0
        self._period_err_max_ns = 0
        self._t0_ns = 0
        self._last_start_ns = 0
        self._last_lateness_ns = 0

    def stats(self) -> LoopStats:
        """A snapshot of the statistics; safe to call from another thread while the loop runs."""
        n, n_p = self._n, self._n_period
        h = self._history
        lat = self._lateness[: min(n, h)].copy()
        per = self._period_err[: min(n_p, h)].copy()
        exe = self._exec[: min(n, h)].copy()

        def pct(a: np.ndarray, q: float) -> float:
            return float(np.percentile(a, q)) if a.size else 0.0

        return LoopStats(
            period_s=self.period_s,
            cycles=n,
            overruns=self._overruns,
            missed_cycles=self._missed,
            elapsed_s=(self._last_start_ns - self._t0_ns) * 1e-9 if n else 0.0,
            drift_s=self._last_lateness_ns * 1e-9,
            period_error_p50_s=pct(per, 50),
            period_error_p99_s=pct(per, 99),
            period_error_max_s=self._period_err_max_ns * 1e-9,
            lateness_p50_s=pct(lat, 50),
            lateness_p99_s=pct(lat, 99),
            exec_mean_s=self._exec_sum_ns * 1e-9 / n if n else 0.0,
            exec_p50_s=pct(exe, 50),
            exec_p99_s=pct(exe, 99),
            exec_max_s=self._exec_max_ns * 1e-9,
            overrun_policy=self.overrun_policy,
            stop_reason=self._stop_reason,
            realtime=str(self._realtime_report),
        )

    # -- running --------------------------------------------------------------------------------

    @property
    def running(self) -> bool:
        return self._run_lock.locked()

    def request_stop(self, reason: str = "stop requested") -> None:
        """Ask the loop to stop at the next cycle boundary. Callable from any thread, a step, or a signal handler."""
        if not self._stop.is_set():
            self._stop_reason = reason
        self._stop.set()

    def run(
        self,
        step: Callable[[Tick], object] | None = None,
        *,
        cycles: int | None = None,
        duration_s: float | None = None,
        handle_signals: bool = True,
    ) -> LoopStats:
        """Run until ``cycles`` steps have run, ``duration_s`` of deadlines have passed, or a stop.
        Runs ``safe_action`` on every exit and returns the final :class:`LoopStats`."""
        step = step if step is not None else self.step
        if step is None:
            raise EdgeValueError("FixedRateLoop.run needs a step callable (pass step= here or to the constructor)")
        if cycles is not None and cycles < 0:
            raise EdgeValueError(f"cycles must be >= 0, got {cycles}")
        if duration_s is not None and not duration_s >= 0:
            raise EdgeValueError(f"duration_s must be >= 0 seconds, got {duration_s}")
        if not self._run_lock.acquire(blocking=False):
            raise OperationError(f"loop {self.name!r} is already running; one run at a time")
        restore_signals: list = []
        try:
            self._reset_stats()
            self._error = None
            self._stop_reason = "running"
            if self._thread is None or threading.current_thread() is not self._thread:
                self._stop.clear()  # a stop requested before start() of a thread run still counts
            if handle_signals and threading.current_thread() is threading.main_thread():
                restore_signals = self._install_signal_handlers()
            self._realtime_report = apply_realtime(self.realtime)
            try:
                self._cycle(step, cycles, duration_s)
            except BaseException as exc:
                self._stop_reason = f"step raised {type(exc).__name__}: {exc}"
                raise
            finally:
                self._run_safe_action()
                self._realtime_report.undo()
        finally:
            for signum, previous in restore_signals:
                signal.signal(signum, previous)
            self._run_lock.release()
        return self.stats()

    def _cycle(self, step: Callable[[Tick], object], cycles: int | None, duration_s: float | None) -> None:
        clock, stop = self.clock, self._stop
        P = self._period_ns
        h = self._history
        skip = self.overrun_policy == "skip"
        t0 = _ns(clock.now())
        self._t0_ns = self._last_start_ns = t0
        end_ns = None if duration_s is None else t0 + _ns(duration_s)
        lateness, period_err, exec_arr = self._lateness, self._period_err, self._exec
        k = 0
        missed_now = 0
        prev_start = prev_k = None
        while True:
            if stop.is_set():
                self._note_stop()
                return
            if cycles is not None and self._n >= cycles:
                self._stop_reason = f"{cycles} cycles done"
                return
            deadline = t0 + k * P
            if end_ns is not None and deadline >= end_ns:
                self._stop_reason = f"{duration_s} s done"
                return
            clock.sleep_until(deadline * 1e-9)
            if stop.is_set():
                self._note_stop()
                return
            start = _ns(clock.now())
            dt_ns = start - prev_start if prev_start is not None else P
            step(Tick(k, deadline * 1e-9, start * 1e-9, dt_ns * 1e-9, missed_now, self.period_s))
            end = _ns(clock.now())

            i = self._n % h
            late = start - deadline
            lateness[i] = late * 1e-9
            ex = end - start
            exec_arr[i] = ex * 1e-9
            self._exec_sum_ns += ex
            if ex > self._exec_max_ns:
                self._exec_max_ns = ex
            if prev_start is not None:
                err = abs(start - prev_start - (k - prev_k) * P)
                period_err[self._n_period % h] = err * 1e-9
                self._n_period += 1
                if err > self._period_err_max_ns:
                    self._period_err_max_ns = err
            self._last_start_ns = start
            self._last_lateness_ns = late
            self._n += 1
            prev_start, prev_k = start, k

            next_deadline = deadline + P
            missed_now = 0
            if end > next_deadline:
                self._overruns += 1
                if skip:
                    # Deadlines at or before `end` other than the one exactly at `end` are lost.
                    missed_now = -(-(end - next_deadline) // P)
                    self._missed += missed_now
            k += 1 + missed_now

    def _note_stop(self) -> None:
        if self._stop_reason == "running":  # stop() raced the thread's start
            self._stop_reason = "stop requested"

    def _run_safe_action(self) -> None:
        if self.safe_action is None:
            return
        try:
            self.safe_action()
        except Exception:
            log.exception("loop %r: safe action %r failed", self.name, self.safe_action)
            raise

    def _install_signal_handlers(self) -> list:
        restore = []

        def handler(signum, _frame):
            if self._stop.is_set() and signum == signal.SIGINT:
                # A second Ctrl-C while a step hangs: escape (the safe action still runs).
                raise KeyboardInterrupt
            self.request_stop(f"signal {signal.Signals(signum).name}")

        for signum in (signal.SIGINT, signal.SIGTERM):
            try:
                restore.append((signum, signal.signal(signum, handler)))
            except (ValueError, OSError):  # pragma: no cover - not the main thread / not settable
                pass
        return restore

    # -- background thread ------------------------------------------------------------------------

    def start(self, step: Callable[[Tick], object] | None = None, *, cycles: int | None = None, duration_s: float | None = None) -> "FixedRateLoop":
        """Run the loop in a background thread (named after the loop). Returns self."""
        if self._thread is not None and self._thread.is_alive():
            raise OperationError(f"loop {self.name!r} is already running in a thread")
        self._stop.clear()
        self._error = None

        def target() -> None:
            try:
                self.run(step, cycles=cycles, duration_s=duration_s, handle_signals=False)
            except BaseException as exc:  # handed to stop()/join()
                self._error = exc

        self._thread = threading.Thread(target=target, name=self.name, daemon=True)
        self._thread.start()
        return self

    def join(self, timeout: float | None = None) -> LoopStats:
        """Wait for a background run to end; re-raises the step's exception; returns the stats."""
        t = self._thread
        if t is not None:
            t.join(timeout)
            if t.is_alive():
                raise EdgeTimeoutError(f"loop {self.name!r} did not stop within {timeout} s (a step is blocking?)")
            self._thread = None
        if self._error is not None:
            err, self._error = self._error, None
            raise err
        return self.stats()

    def stop(self, timeout: float | None = 1.0) -> LoopStats:
        """Request a stop and, for a background run, join it within ``timeout`` seconds."""
        self.request_stop()
        if self._thread is not None and threading.current_thread() is self._thread:
            return self.stats()  # called from inside a step: the loop ends after this cycle
        return self.join(timeout)

    def __enter__(self) -> "FixedRateLoop":
        return self

    def __exit__(self, *exc) -> None:
        if self._thread is not None:
            try:
                self.stop()
            except BaseException:
                if exc[0] is None:
                    raise


def wall_clock_exec_us(step_wall_s: np.ndarray) -> dict[str, float | int]:
    """The app steps' wall-clock execution time: mean, p50, p99 and max in µs, and the step count."""
    us = np.asarray(step_wall_s, dtype=np.float64) * 1e6
    if us.size == 0:
        return {"steps": 0, "mean": math.nan, "p50": math.nan, "p99": math.nan, "max": math.nan}
    return {"steps": int(us.size), "mean": float(us.mean()), "p50": float(np.percentile(us, 50)),
            "p99": float(np.percentile(us, 99)), "max": float(us.max())}
