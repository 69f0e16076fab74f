"""FixedRateLoop: exact schedule, drift, overrun accounting, stop paths and the safe action, on SimClock."""

from __future__ import annotations

import logging
import os
import signal
import threading

import pytest

from edge.clock import MonotonicClock
from edge.control.loop import FixedRateLoop
from edge.control.realtime import RealtimeOptions, apply_realtime
from edge.errors import EdgeValueError, OperationError
from hil_sim.clock import SimClock


def test_zero_drift_over_a_long_lockstep_run_with_a_plant_ticker():
    clock = SimClock()
    plant_steps = []
    clock.add_ticker(0.001, plant_steps.append)  # 1 kHz plant, 100 Hz controller
    ticks = []
    loop = FixedRateLoop(0.01, clock=clock)
    stats = loop.run(ticks.append, cycles=100_000)
    assert stats.cycles == 100_000
    assert stats.drift_s == 0.0 and stats.period_error_max_s == 0.0 and stats.lateness_p99_s == 0.0
    assert stats.overruns == 0 and stats.missed_cycles == 0
    last = ticks[-1]
    assert last.index == 99_999 and round(last.deadline_s * 1e9) == 99_999 * 10_000_000
    assert last.start_s == last.deadline_s and last.dt_s == pytest.approx(0.01)
    assert len(plant_steps) == 999_990  # the plant advanced exactly as far as the last cycle's start
    assert stats.elapsed_s == pytest.approx(999.99)


def test_duration_budget_and_exec_time_from_spend():
    clock = SimClock()
    loop = FixedRateLoop(0.002, clock=clock)  # 500 Hz
    stats = loop.run(lambda tick: clock.spend(0.0005), duration_s=1.0)
    assert stats.cycles == 500 and stats.overruns == 0
    assert stats.exec_max_s == pytest.approx(0.0005) and stats.exec_p50_s == pytest.approx(0.0005)
    assert stats.drift_s == 0.0 and "1.0 s done" in stats.stop_reason


@pytest.mark.parametrize("policy", ["skip", "catch_up"])
def test_overruns_are_counted_exactly(policy):
    period = 0.01
    slow = {3: 1.5, 10: 2.5, 11: 1.2, 50: 0.999, 60: 1.0}  # cycle number -> work in periods
    clock = SimClock()
    ticks = []

    def step(tick):
        ticks.append(tick)
        clock.spend(slow.get(len(ticks) - 1, 0.1) * period)

    stats = FixedRateLoop(period, clock=clock, overrun_policy=policy).run(step, cycles=100)
    # 0.999 and exactly 1.0 period end on or before the next deadline: not overruns.
    if policy == "skip":
        assert stats.overruns == 3
        # 1.5 -> 1 missed; 2.5 -> 2; 1.2 (starting on time again) -> 1
        assert stats.missed_cycles == 4
        assert sum(t.missed for t in ticks) == 4
        assert [t.index for t in ticks[3:6]] == [3, 5, 6]
        for t in ticks:  # every start is back on the original grid
            assert round(t.start_s * 1e9) == t.index * 10_000_000
        assert stats.drift_s == 0.0
    else:
        # Catching up, cycle 12 starts at 13.7 periods and ends after its next deadline (13): a 4th.
        assert stats.overruns == 4
        assert stats.missed_cycles == 0
        assert [t.index for t in ticks] == list(range(100))
        late = [t for t in ticks if t.start_s > t.deadline_s]
        assert late and ticks[-1].start_s == ticks[-1].deadline_s  # caught up again


def test_stop_from_another_thread_runs_the_safe_action_once():
    calls = []
    loop = FixedRateLoop(0.002, clock=MonotonicClock(), safe_action=lambda: calls.append("brake"))
    seen = threading.Event()
    steps = []

    def step(tick):
        # Count steps, not tick.index: under load the wall-clock loop skips deadlines, which the index
        # counts. When the sixth step runs, five have completed and are in the live statistics.
        steps.append(tick.index)
        if len(steps) >= 6:
            seen.set()

    loop.start(step)
    assert seen.wait(10)
    live = loop.stats()
    assert live.cycles >= 5 and loop.running
    final = loop.stop(timeout=5)
    assert calls == ["brake"] and not loop.running
    assert final.cycles >= live.cycles and final.stop_reason == "stop requested"


def test_exception_in_step_runs_safe_action_and_reaches_the_caller():
    calls = []
    clock = SimClock()

    def step(tick):
        if tick.index == 7:
            raise RuntimeError("sensor exploded")

    loop = FixedRateLoop(0.01, clock=clock, safe_action=lambda: calls.append(clock.now()))
    with pytest.raises(RuntimeError, match="sensor exploded"):
        loop.run(step)
    assert calls == [pytest.approx(0.07)]
    assert "RuntimeError" in loop.stats().stop_reason
    # and from a background thread, the exception comes out of stop()/join()
    loop.start(step)
    with pytest.raises(RuntimeError, match="sensor exploded"):
        loop.join(timeout=10)
    assert len(calls) == 2


def test_failing_safe_action_is_not_swallowed():
    def brake():
        raise OSError("driver gone")

    with pytest.raises(OSError, match="driver gone"):
        FixedRateLoop(0.01, clock=SimClock(), safe_action=brake).run(lambda t: None, cycles=3)


def test_sigterm_stops_the_loop_cleanly_and_handlers_are_restored():
    calls = []
    previous = signal.getsignal(signal.SIGTERM)

    def step(tick):
        if tick.index == 3:
            os.kill(os.getpid(), signal.SIGTERM)

    stats = FixedRateLoop(0.01, clock=SimClock(), safe_action=lambda: calls.append(1)).run(step, cycles=1000)
    assert stats.cycles == 4 and "SIGTERM" in stats.stop_reason and calls == [1]
    assert signal.getsignal(signal.SIGTERM) is previous


def test_request_stop_from_inside_a_step():
    loop = FixedRateLoop(0.01, clock=SimClock())
    stats = loop.run(lambda t: t.index == 9 and loop.request_stop("enough"))
    assert stats.cycles == 10 and stats.stop_reason == "enough"


def test_one_run_at_a_time_and_argument_checks():
    loop = FixedRateLoop(0.01, clock=SimClock())
    with pytest.raises(OperationError):
        loop.run(lambda t: loop.run(lambda t2: None, cycles=1), cycles=1)
    for bad in (0, -1, float("nan"), float("inf")):
        with pytest.raises(EdgeValueError):
            FixedRateLoop(bad)
    with pytest.raises(EdgeValueError):
        FixedRateLoop(0.01, overrun_policy="panic")
    with pytest.raises(EdgeValueError):
        FixedRateLoop(0.01, clock=SimClock()).run(cycles=1)


def test_realtime_refusals_are_reported_once_not_raised(caplog):
    caplog.set_level(logging.WARNING, logger="edge.control")
    impossible = RealtimeOptions(fifo_priority=1000, cpus={4096})
    for _ in range(2):
        report = apply_realtime(impossible)
        assert len(report.refused) == 2 and not report.applied
        assert "outside" in report.refused[0] and "4096" in report.refused[1]
    warnings = [r for r in caplog.records if "real-time setup" in r.getMessage()]
    assert len(warnings) == 2  # one per distinct refusal, not per call


def test_realtime_measures_that_are_permitted_apply_and_undo():
    import gc

    cpus = set(os.sched_getaffinity(0))
    opts = RealtimeOptions(cpus={min(cpus)}, freeze_gc=True)
    stats = FixedRateLoop(0.01, clock=SimClock(), realtime=opts).run(
        lambda t: (os.sched_getaffinity(0) == {min(cpus)}) or pytest.fail("affinity not applied"), cycles=3)
    assert "pinned to CPUs" in stats.realtime and "garbage collector frozen" in stats.realtime
    assert os.sched_getaffinity(0) == cpus and gc.get_freeze_count() == 0


def test_monotonic_clock_loop_keeps_its_schedule_absolute():
    """On the real clock the deadlines stay on the grid: each start is at or after its own deadline
    and the step sees the index that the elapsed time implies (no timing thresholds asserted)."""
    ticks = []
    stats = FixedRateLoop(0.001, clock=MonotonicClock()).run(ticks.append, cycles=50)
    t0 = ticks[0].deadline_s
    for t in ticks:
        assert t.start_s >= t.deadline_s
        assert t.deadline_s == pytest.approx(t0 + t.index * 0.001, abs=1e-9)
    assert stats.cycles == 50 and stats.overruns + stats.missed_cycles >= 0


def test_second_ctrl_c_escapes_a_hanging_step_and_still_brakes():
    calls = []

    def step(tick):
        if tick.index == 2:
            os.kill(os.getpid(), signal.SIGINT)  # first: a clean stop at the next boundary...
            os.kill(os.getpid(), signal.SIGINT)  # ...second, while the step still runs: escape now

    loop = FixedRateLoop(0.01, clock=SimClock(), safe_action=lambda: calls.append(1))
    with pytest.raises(KeyboardInterrupt):
        loop.run(step, cycles=100)
    assert calls == [1] and loop.stats().cycles == 2
