"""Failsafe in lockstep: a stalled, NaN or missing estimate triggers the safe action within one period."""

from __future__ import annotations

import math

import pytest

from edge.control.failsafe import Failsafe
from edge.control.handoff import SlotReader, SlotWriter
from edge.control.loop import FixedRateLoop
from edge.control.pid import PID
from edge.errors import EdgeValueError
from hil_sim.clock import SimClock


class Estimator:
    """Stands in for the inference process: writes an angle into the slot at its own rate,
    except while ``stalled`` (a hung or dead process) and with ``nan`` (a broken model output)."""

    def __init__(self, writer: SlotWriter, clock: SimClock):
        self.writer, self.clock = writer, clock
        self.stalled = False
        self.nan = False
        self.last_write_s = None

    def tick(self, t_s: float) -> None:
        if self.stalled:
            return
        self.writer.write_values((math.nan if self.nan else 0.01,))
        self.last_write_s = t_s


@pytest.fixture
def rig():
    clock = SimClock()
    writer = SlotWriter(("angle_rad",), clock=clock)
    reader = SlotReader(writer.name, clock=clock, fields=("angle_rad",))
    est = Estimator(writer, clock)
    clock.add_ticker(1 / 60, est.tick)  # a 60 Hz camera model, as on a Pi 3B
    yield clock, est, reader
    reader.close()
    writer.close()


def test_stall_is_caught_within_one_period_and_recovery_is_counted(rig):
    clock, est, reader = rig
    period, max_age = 0.01, 0.05
    actions, resets = [], []
    guard = Failsafe(max_age, safe_action=lambda: actions.append(clock.now()), on_recover=lambda: resets.append(clock.now()))
    pid = PID(2.0, 0.5)
    used = []

    def step(tick):
        t = tick.start_s
        if t >= 1.0 and t < 1.5:
            est.stalled = True
        elif t >= 1.5:
            est.stalled = False
        if 2.0 <= t < 2.2:
            est.nan = True
        elif t >= 2.2:
            est.nan = False
        s = reader.read()
        if guard.check(s):
            used.append(pid.update(s["angle_rad"], tick.dt_s))

    stats = FixedRateLoop(period, clock=clock, safe_action=lambda: actions.append("exit")).run(step, duration_s=3.0)
    assert stats.cycles == 300
    assert guard.lost_events == 2 and guard.stale_events == 1 and guard.nonfinite_events == 1
    assert guard.recoveries == 2
    # The last write before the stall was at <= 1.0 s; the first cycle that saw age > max_age braked.
    last_write = max(k / 60 for k in range(61) if k / 60 < 1.0)
    stale_trip = next(a for a in actions if isinstance(a, float) and a > 1.0)
    assert 0 < stale_trip - (last_write + max_age) <= period + 1e-12
    # Braking is repeated every lost cycle; control resumed only on fresh, finite data.
    assert resets[0] == pytest.approx(0.02)  # first data is written at 1/60 s, seen by the 0.02 s cycle
    assert len(resets) == 3  # first data, after the stall, after the NaN burst
    assert actions[-1] == "exit"
    assert all(math.isfinite(u) for u in used)


def test_nan_is_caught_in_the_very_cycle_it_is_read():
    calls = []
    guard = Failsafe(0.05, safe_action=lambda: calls.append(1))
    assert guard.check_values(0.001, (0.1,))
    assert not guard.check_values(0.001, (float("nan"),)) and calls == [1]
    assert guard.reason == "non-finite"
    assert not guard.check_values(float("nan"), (0.1,))  # a NaN age is stale, not fresh
    assert guard.check_values(0.001, (0.1,)) and guard.recoveries == 1


def test_waiting_for_first_data_brakes_but_is_no_loss_event():
    calls = []
    guard = Failsafe(0.05, safe_action=lambda: calls.append(1), repeat_safe_action=False)
    for _ in range(5):
        assert not guard.check_values(math.inf)
    assert guard.state == "waiting" and guard.lost_events == 0 and calls == [1] and guard.lost_cycles == 5


def test_recover_after_needs_consecutive_fresh_samples():
    calls = []
    guard = Failsafe(0.05, safe_action=lambda: calls.append(1), recover_after=3)
    assert [guard.check_values(0.0, (1.0,)) for _ in range(3)] == [False, False, True]  # from waiting too
    assert guard.ok
    assert not guard.check_values(1.0, (1.0,))
    assert not guard.check_values(0.0, (1.0,))
    assert not guard.check_values(0.0, (1.0,))
    assert not guard.check_values(1.0, (1.0,))  # a stale one in between restarts the count
    for expected in (False, False, True):
        assert guard.check_values(0.0, (1.0,)) is expected
    assert guard.lost_events == 1 and guard.recoveries == 1


def test_argument_checks():
    with pytest.raises(EdgeValueError):
        Failsafe(0.0, safe_action=lambda: None)
    with pytest.raises(EdgeValueError):
        Failsafe(0.1, safe_action=None)
    with pytest.raises(EdgeValueError):
        Failsafe(0.1, safe_action=lambda: None, recover_after=0)


def test_the_age_limit_can_change_per_check_and_a_bad_one_is_refused():
    calls = []
    guard = Failsafe(0.25, safe_action=lambda: calls.append(1))
    assert guard.check_values(0.1, (0.1,))                          # within fusion's 250 ms
    assert not guard.check_values(0.1, (0.1,), max_age_s=0.035)     # the camera alone's 35 ms: stale now
    assert guard.stale_events == 1 and calls == [1] and guard.max_age_s == 0.035
    assert guard.check_values(0.02, (0.1,)) and guard.max_age_s == 0.035   # None keeps the limit
    with pytest.raises(EdgeValueError):
        guard.check_values(0.02, (0.1,), max_age_s=math.nan)
    assert guard.max_age_s == 0.035


# Found by mutation testing (benchmarks/mutation_score.py): each test below guards a line whose mutants survived.


def test_an_estimate_exactly_max_age_old_is_still_fresh_and_one_older_is_stale():
    calls = []
    guard = Failsafe(0.05, safe_action=lambda: calls.append(1))
    assert guard.check_values(0.05, (0.1,)) and guard.state == "ok" and guard.reason == ""
    assert not guard.check_values(math.nextafter(0.05, 1.0), (0.1,)) and calls == [1]
    assert guard.state == "lost" and guard.reason == "stale (age 0.0500 s, limit 0.05 s)"  # how stale, for the log
    assert guard.counters() == {"lost_events": 1, "stale_events": 1, "nonfinite_events": 0, "recoveries": 0,
                                "lost_cycles": 1, "safe_actions": 1}


def test_a_non_finite_value_is_its_own_kind_of_loss():
    guard = Failsafe(0.05, safe_action=lambda: None)
    assert guard.check_values(0.0, (0.1, 0.2))
    assert not guard.check_values(0.0, (0.1, math.inf))
    assert guard.state == "lost" and guard.reason == "non-finite"
    assert (guard.lost_events, guard.stale_events, guard.nonfinite_events, guard.lost_cycles) == (1, 0, 1, 1)
    assert guard.check_values(0.0) and guard.ok and guard.reason == ""  # no values at all: nothing non-finite
    assert not guard.check_values(0.0, (math.nan,)) and guard.nonfinite_events == guard.lost_events == 2


def test_a_sample_never_written_is_lost_whatever_its_age_says():
    class Sample:  # the duck type check() reads: seq 0 is "nothing written yet"
        def __init__(self, seq, age_s, values):
            self.seq, self.age_s, self.values = seq, age_s, values

    class SeqlessSample:  # a source without a sequence number: judged on age and values alone
        age_s, values = 0.0, (1.0,)

    calls = []
    guard = Failsafe(0.05, safe_action=lambda: calls.append(1))
    assert not guard.check(Sample(0, 0.0, (1.0,))) and guard.state == "waiting" and calls == [1]
    assert guard.check(Sample(1, 0.0, (1.0,))) and guard.ok
    assert not guard.check(Sample(2, 0.0, (math.nan,))) and guard.reason == "non-finite"
    assert guard.check(SeqlessSample()) and guard.recoveries == 1


def test_a_real_slot_is_waiting_until_its_first_write():
    clock = SimClock()
    writer = SlotWriter(("angle_rad",), clock=clock)
    reader = SlotReader(writer.name, clock=clock, fields=("angle_rad",))
    try:
        guard = Failsafe(0.05, safe_action=lambda: None)
        assert not guard.check(reader.read()) and guard.state == "waiting"
        writer.write_values((0.01,))
        assert guard.check(reader.read()) and guard.ok
    finally:
        reader.close()
        writer.close()


def test_waiting_then_fresh_is_no_recovery_but_resets_the_controllers():
    resets = []
    guard = Failsafe(0.05, safe_action=lambda: None, on_recover=lambda: resets.append(1))
    assert guard.state == "waiting" and not guard.ok and guard.reason == "no data yet"
    assert not guard.check_values(math.inf) and not guard.check_values(0.0, (math.nan,))
    assert guard.state == "waiting" and guard.lost_events == guard.nonfinite_events == guard.stale_events == 0
    assert guard.check_values(0.0, (1.0,)) and resets == [1] and guard.recoveries == 0
    assert guard.check_values(0.0, (1.0,)) and resets == [1]  # once per return, not per cycle


def test_without_repeat_the_safe_action_runs_once_per_loss_event():
    calls = []
    guard = Failsafe(0.05, safe_action=lambda: calls.append(1), repeat_safe_action=False)
    assert guard.check_values(0.0, (1.0,))
    for _ in range(3):
        assert not guard.check_values(1.0, (1.0,))
    assert calls == [1] and guard.safe_actions == 1 and guard.lost_cycles == 3
    assert guard.check_values(0.0, (1.0,))
    assert not guard.check_values(1.0, (1.0,)) and calls == [1, 1] and guard.lost_events == guard.stale_events == 2


def test_an_unbounded_or_nan_max_age_is_refused():
    for max_age_s in (math.inf, math.nan, -0.1):
        with pytest.raises(EdgeValueError):
            Failsafe(max_age_s, safe_action=lambda: None)
    assert Failsafe(1, safe_action=lambda: None).max_age_s == 1.0
    assert Failsafe(0.05, safe_action=lambda: None, recover_after=1).recover_after == 1


def test_repr_names_the_guard_its_state_and_counters():
    guard = Failsafe(0.05, safe_action=lambda: None, name="angle")
    assert not guard.check_values(math.inf)
    text = repr(guard)
    assert text.startswith("Failsafe('angle', state='waiting'") and "'lost_cycles': 1" in text
    assert repr(Failsafe(0.05, safe_action=lambda: None)).startswith("Failsafe('estimate',")  # the default name
