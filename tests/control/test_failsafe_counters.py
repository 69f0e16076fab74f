"""Failsafe's counters against the calls actually made (found by mutation testing: only the
calls were checked, never the ``safe_actions`` counter that telemetry reports)."""

from __future__ import annotations

import math

from edge.control.failsafe import Failsafe


def test_safe_actions_counts_every_call_of_the_safe_action():
    calls = []
    guard = Failsafe(0.05, safe_action=lambda: calls.append(1))
    for _ in range(3):  # waiting for the first data: braking every cycle
        assert not guard.check_values(math.inf)
    assert guard.safe_actions == len(calls) == 3
    assert guard.check_values(0.0, (1.0,))
    for _ in range(4):  # lost: the event's call, then one per further lost cycle
        assert not guard.check_values(1.0, (1.0,))
    assert guard.safe_actions == len(calls) == 7
    assert guard.counters() == {"lost_events": 1, "stale_events": 1, "nonfinite_events": 0, "recoveries": 0,
                                "lost_cycles": 7, "safe_actions": 7}
