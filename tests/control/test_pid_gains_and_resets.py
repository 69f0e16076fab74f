"""PID gain changes, manual output and the cascade's reset, each with the exact value it must give.

Found by mutation testing (benchmarks/mutation_score.py): these paths were run by the cascade tests but
their results were never compared with a number, so e.g. a reset that left the outer loop's divider count
or its accumulated dt behind went unnoticed.
"""

from __future__ import annotations

import pytest

from edge.control.pid import PID, CascadePID
from edge.errors import EdgeValueError


def test_each_gain_can_be_changed_alone():
    pid = PID(2.0, 1.0, 0.5)
    pid.set_gains(kd=0.3)
    assert pid.gains == (2.0, 1.0, 0.3)
    pid.set_gains(ki=0.7)
    assert pid.gains == (2.0, 0.7, 0.3)
    pid.set_gains(kp=4.0)
    assert pid.gains == (4.0, 0.7, 0.3)


def test_a_gain_change_before_the_first_update_has_nothing_to_absorb():
    pid = PID(2.0, 1.0)
    pid.set_gains(kp=3.0)
    assert pid.integral == 0.0
    assert pid.update(0.0, 0.01, setpoint=1.0) == pytest.approx(3.0 + 1.0 * 1.0 * 0.01)


def test_a_kp_change_is_absorbed_for_the_weighted_setpoint_even_when_ki_equals_the_old_kp():
    # ki == old kp and setpoint != 1 with a weight != 1: the absorbed step is (kp - kp') * (b*r - y).
    pid = PID(2.0, 2.0, setpoint_weight=0.5)
    for _ in range(5):
        u = pid.update(0.25, 0.01, setpoint=2.0)
    pid.set_gains(kp=5.0)
    # Same measurement next cycle: only the integrator moves (ki * e * dt), the kp step is absorbed.
    assert pid.update(0.25, 0.01) == pytest.approx(u + 2.0 * 1.75 * 0.01, abs=1e-12)


def test_a_kp_change_without_bumpless_steps_the_output():
    pid = PID(2.0, 1.0)
    for _ in range(5):
        u = pid.update(0.25, 0.01, setpoint=1.0)
    pid.set_gains(kp=5.0, bumpless=False)
    assert pid.update(0.25, 0.01) == pytest.approx(u + 3.0 * 0.75 + 1.0 * 0.75 * 0.01, abs=1e-12)


def test_manual_output_is_clamped_and_visible_at_once():
    pid = PID(1.0, output_limits=(-1.0, 1.0))
    pid.set_manual(0.4)
    assert pid.output == 0.4  # before any update
    pid.set_manual(7.0)
    assert pid.output == 1.0


def test_back_to_automatic_is_bumpless_with_a_feedforward():
    pid = PID(2.0, 1.0, output_limits=(-5, 5))
    for _ in range(10):
        pid.update(0.5, 0.01, setpoint=1.0, feedforward=0.3)
    pid.set_manual(0.7)
    pid.update(0.5, 0.01, feedforward=0.3)
    pid.set_auto()
    # Same inputs: continues from 0.7 plus one integration step; the feedforward is not counted twice.
    assert pid.update(0.5, 0.01, feedforward=0.3) == pytest.approx(0.7 + 1.0 * 0.5 * 0.01, abs=1e-12)


def test_cascade_reset_restarts_the_divider_and_the_outer_dt():
    outer = PID(0.5, 2.0, output_limits=(-0.2, 0.2), name="speed")
    cas = CascadePID(outer, PID(10.0, name="angle"), outer_divider=3)
    cas.update(1.0, 0.9, 0.0, 0.01)
    cas.update(1.0, 0.9, 0.0, 0.01)  # mid-count, 0.01 s of outer dt accumulated
    cas.reset()
    cas.update(1.0, 0.8, 0.0, 0.01)
    # The outer loop ran on the first update after the reset, over that update's dt alone.
    assert outer.integral == pytest.approx(2.0 * 0.2 * 0.01)
    assert cas.inner_setpoint == pytest.approx(0.5 * 0.2 + 2.0 * 0.2 * 0.01)


def test_cascade_reset_in_manual_keeps_the_inner_setpoint_at_the_tracked_angle():
    cas = CascadePID(PID(0.05, 0.02, output_limits=(-0.15, 0.15)), PID(3.0, 2.0), inner_offset=0.01)
    cas.set_manual(0.0)
    cas.update(0.0, 0.0, 0.05, 0.01)  # the outer loop tracks "hold 0.05 rad"
    cas.reset()
    assert cas.inner_setpoint == pytest.approx(0.05)


def _one_saturated_step(pid: PID, setpoint: float) -> tuple[float, float]:
    """From rest, one update far from the setpoint: (the tentative integral, the unsaturated output)."""
    pid.update(0.0, 0.01, setpoint=setpoint)
    return pid.terms.i, pid.terms.unsaturated


@pytest.mark.parametrize("kp, ki, kd, expected_gain", [
    (2.0, 0.5, 0.02, 1 / (4.0 * 0.01) ** 0.5),  # PID: 1/sqrt(Ti*Td), Ti = kp/ki = 4 s, Td = kd/kp = 0.01 s
    (0.8, 0.5, 0.0, 0.5 / 0.8),  # PI: 1/Ti
])
def test_back_calculation_bleeds_the_integrator_with_the_default_tracking_gain(kp, ki, kd, expected_gain):
    pid = PID(kp, ki, kd, output_limits=(-1.0, 1.0))
    i, v = _one_saturated_step(pid, setpoint=10.0)
    assert v > 1.0
    assert pid.integral == pytest.approx(i + min(1.0, expected_gain * 0.01) * (1.0 - v), abs=1e-12)


def test_back_calculation_without_a_proportional_part_puts_the_integrator_at_the_limit():
    pid = PID(0.0, 1.0, output_limits=(-1.0, 1.0))
    _one_saturated_step(pid, setpoint=1000.0)
    assert pid.integral == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("limits", [(float("nan"), 1.0), (-1.0, float("nan")), (1.0, 1.0)])
def test_limits_must_be_numbers_with_lower_below_upper(limits):
    with pytest.raises(EdgeValueError):
        PID(1.0, output_limits=limits)


def test_the_setpoint_defaults_to_zero():
    assert PID(2.0).update(0.5, 0.01) == pytest.approx(-1.0)


def test_a_new_cascade_runs_the_outer_loop_every_update_over_that_updates_dt():
    outer = PID(0.5, 2.0, output_limits=(-0.2, 0.2))
    cas = CascadePID(outer, PID(10.0), inner_offset=0.01)
    assert cas.inner_setpoint == pytest.approx(0.01)  # before any update: the offset plus the outer output 0
    cas.update(1.0, 0.8, 0.0, 0.01)
    assert outer.integral == pytest.approx(2.0 * 0.2 * 0.01)
    cas.update(1.0, 0.9, 0.0, 0.01)
    assert outer.integral == pytest.approx(2.0 * 0.2 * 0.01 + 2.0 * 0.1 * 0.01)


def test_a_cascade_built_on_a_manual_outer_loop_starts_from_its_output():
    outer = PID(0.5, output_limits=(-0.2, 0.2))
    outer.set_manual(0.1)
    assert CascadePID(outer, PID(10.0), inner_offset=0.01).inner_setpoint == pytest.approx(0.11)


def test_an_even_divider_runs_the_outer_loop_every_second_update_over_the_summed_dt():
    outer = PID(0.5, 2.0, output_limits=(-0.2, 0.2))
    cas = CascadePID(outer, PID(10.0), outer_divider=2)
    for speed in (0.8, 0.6, 0.8):
        cas.update(1.0, speed, 0.0, 0.01)
    # The outer loop ran on updates 1 and 3 (never seeing 0.6): the second time over the 0.02 s since its last run.
    assert outer.integral == pytest.approx(2.0 * 0.2 * 0.01 + 2.0 * 0.2 * 0.02)


@pytest.mark.parametrize("divider", [0, -1, 1.5])
def test_the_divider_must_be_a_whole_number_of_at_least_one(divider):
    with pytest.raises(EdgeValueError):
        CascadePID(PID(1.0), PID(1.0), outer_divider=divider)


@pytest.mark.parametrize("bad_dt", [float("inf"), 0.0])
def test_a_refused_cascade_step_leaves_the_cascade_as_it_was(bad_dt):
    outer = PID(0.5, 2.0, output_limits=(-0.2, 0.2))
    cas = CascadePID(outer, PID(10.0), outer_divider=2)
    with pytest.raises(EdgeValueError):
        cas.update(1.0, 0.8, 0.0, bad_dt)
    cas.update(1.0, 0.8, 0.0, 0.01)  # then a normal first step, over its own dt
    assert outer.integral == pytest.approx(2.0 * 0.2 * 0.01)


def test_conditional_anti_windup_stops_integrating_only_further_into_saturation():
    pid = PID(1.0, 10.0, output_limits=(-1.0, 1.0), anti_windup="conditional")
    pid.update(0.0, 0.01, setpoint=5.0)  # high and pushing higher: the integrator holds
    assert pid.integral == 0.0 and pid.terms.i == 0.0 and pid.terms.unsaturated == pytest.approx(5.0)
    pid.update(0.0, 0.01, setpoint=-5.0)  # low and pushing lower: it holds too
    assert pid.integral == 0.0
    pid.update(0.5, 0.01, setpoint=0.0, feedforward=10.0)  # high, but the error pulls back: it integrates
    assert pid.integral == pytest.approx(10.0 * -0.5 * 0.01)
    pid.reset()
    pid.update(-0.5, 0.01, setpoint=0.0, feedforward=-10.0)  # low, the error pulls back up by a little
    assert pid.integral == pytest.approx(10.0 * 0.5 * 0.01)


def test_conditional_anti_windup_terms_add_up_with_derivative_and_feedforward():
    pid = PID(1.5, 8.0, 0.2, output_limits=(-0.5, 0.5), anti_windup="conditional")
    held = 0
    for k in range(60):
        before = pid.integral
        pid.update(0.4 * (k % 7) - 1.0, 0.01, setpoint=1.0, feedforward=0.3)
        t = pid.terms
        assert t.p + t.i + t.d + t.feedforward == pytest.approx(t.unsaturated, abs=1e-12)
        held += t.saturated and pid.integral == before and t.i == before
    assert held > 0  # the held-integrator branch ran


def test_manual_terms_add_up_to_the_manual_output_and_say_manual():
    pid = PID(2.0, 1.0, 0.3, output_limits=(-5, 5))
    pid.update(0.1, 0.01, setpoint=1.0)
    pid.set_manual(0.7)
    pid.update(0.4, 0.01, setpoint=1.0, feedforward=0.2)  # moving: a derivative term, and a feedforward
    t = pid.terms
    assert t.d != 0.0 and t.manual and not t.saturated
    assert t.p + t.i + t.d + t.feedforward == pytest.approx(0.7, abs=1e-12)
    assert t.unsaturated == t.output == 0.7 and t.error == pytest.approx(0.6) and pid.integral == t.i
    pid.set_auto()
    pid.update(0.4, 0.01, setpoint=1.0, feedforward=0.2)
    assert not pid.terms.manual and pid.terms.error == pytest.approx(0.6)


@pytest.mark.parametrize("manual", [None, 0.4])
def test_reset_terms_show_the_output_and_the_mode(manual):
    pid = PID(2.0, 1.0, output_limits=(-1, 1))
    if manual is not None:
        pid.set_manual(manual)
    pid.update(0.3, 0.01, setpoint=1.0)
    pid.reset()
    assert pid.terms.output == pid.output == (manual or 0.0)
    assert pid.terms.manual is (manual is not None)


@pytest.mark.parametrize("kwargs", [{"tracking_gain": 0.0}, {"tracking_gain": -1.0}, {"tracking_gain": float("inf")},
                                    {"derivative_cutoff_hz": 0.0}, {"derivative_cutoff_hz": -5.0},
                                    {"derivative_cutoff_hz": float("inf")}])
def test_tracking_gain_and_cutoff_must_be_positive_and_finite(kwargs):
    with pytest.raises(EdgeValueError):
        PID(1.0, 1.0, **kwargs)


def test_an_explicit_small_tracking_gain_and_cutoff_are_accepted_and_the_gain_is_used():
    PID(1.0, 1.0, 0.1, derivative_cutoff_hz=0.5)
    pid = PID(2.0, 0.5, output_limits=(-1.0, 1.0), tracking_gain=0.5)
    i, v = _one_saturated_step(pid, setpoint=10.0)
    assert pid.integral == pytest.approx(i + 0.5 * 0.01 * (1.0 - v), abs=1e-12)
