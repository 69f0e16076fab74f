"""PID against simple-pid and analytic responses; anti-windup, bumpless transfer, guards; the cascade."""

from __future__ import annotations

import math

import numpy as np
import pytest
from simple_pid import PID as SimplePID

from edge.control.pid import PID, CascadePID
from edge.errors import EdgeValueError


def first_order_plant(gain: float, tau_s: float, dt_s: float):
    """Exact zero-order-hold discretisation of y' = (gain*u - y)/tau."""
    a = math.exp(-dt_s / tau_s)
    state = {"y": 0.0}

    def step(u: float) -> float:
        state["y"] = a * state["y"] + (1 - a) * gain * u
        return state["y"]

    return step


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("limited", [False, True])
def test_agrees_with_simple_pid(seed, limited):
    rng = np.random.default_rng(seed)
    kp, ki, kd = rng.uniform(0.1, 3.0, 3)
    limits = (-1.5, 2.0) if limited else (None, None)
    dt = 0.01
    ours = PID(kp, ki, kd, setpoint=1.0, output_limits=limits, anti_windup="clamp" if limited else "none")
    theirs = SimplePID(kp, ki, kd, setpoint=1.0, sample_time=None, output_limits=limits)
    saturated = 0
    for k in range(400):
        if k == 150:
            ours.setpoint = theirs.setpoint = -0.5
        # An exogenous measurement (a closed loop with random gains may diverge): slow wave + noise.
        y_meas = 0.8 * math.sin(k * 0.03) + rng.normal(0, 0.05)
        u_ours = ours.update(y_meas, dt)
        u_theirs = theirs(y_meas, dt=dt)
        assert u_ours == pytest.approx(u_theirs, rel=1e-12, abs=1e-12)
        assert (ours.terms.p, ours.terms.i, ours.terms.d) == pytest.approx(theirs.components, rel=1e-12, abs=1e-12)
        saturated += ours.terms.saturated
    if limited:
        assert saturated > 0  # the comparison covered saturation too


def test_p_only_closed_loop_settles_at_the_analytic_offset():
    kp, gain, dt = 4.0, 0.5, 0.001
    pid = PID(kp)
    plant = first_order_plant(gain, 0.05, dt)
    y = 0.0
    for _ in range(5000):
        y = plant(pid.update(y, dt, setpoint=1.0))
    # P control of a first-order plant: y_ss = K kp / (1 + K kp) r
    assert y == pytest.approx(gain * kp / (1 + gain * kp), rel=1e-6)


def test_pi_closed_loop_removes_the_offset():
    pid = PID(4.0, 20.0)
    plant = first_order_plant(0.5, 0.05, 0.001)
    y = 0.0
    for _ in range(20000):
        y = plant(pid.update(y, 0.001, setpoint=1.0))
    assert y == pytest.approx(1.0, abs=1e-6)
    assert pid.integral == pytest.approx(1.0 / 0.5 - 4.0 * 0.0, abs=1e-4)  # all of u from I at rest


def test_open_loop_terms_match_analytic_ramp_and_filtered_derivative():
    kp, ki, kd, dt = 2.0, 3.0, 0.5, 0.01
    pid = PID(kp, ki, kd, setpoint=1.0)
    for _ in range(1, 51):  # constant error 1: P constant, I a ramp
        pid.update(0.0, dt)
    assert pid.terms.p == pytest.approx(kp) and pid.terms.i == pytest.approx(ki * 50 * dt)
    # Measurement ramp y = rate*t through a derivative low-pass of cutoff fc (backward Euler):
    # D_k = -kd*rate*(1 - (tf/(tf+dt))**k) after the first (reference) sample.
    fc, rate = 5.0, 2.0
    tf = 1 / (2 * math.pi * fc)
    pid = PID(0.0, 0.0, kd, derivative_cutoff_hz=fc)
    pid.update(0.0, dt)
    for k in range(1, 40):
        pid.update(rate * k * dt, dt)
        assert pid.terms.d == pytest.approx(-kd * rate * (1 - (tf / (tf + dt)) ** k), rel=1e-9)
    unfiltered = PID(0.0, 0.0, kd)
    unfiltered.update(0.0, dt)
    unfiltered.update(rate * dt, dt)
    assert unfiltered.terms.d == pytest.approx(-kd * rate)


def _windup_run(anti_windup: str):
    """Setpoint out of reach for 2 s (actuator limited), then back in reach: how long until the
    output leaves saturation, and the integrated absolute error (IAE) after the change."""
    dt = 0.01
    pid = PID(1.0, 2.0, output_limits=(-1.0, 1.0), anti_windup=anti_windup)
    plant = first_order_plant(1.0, 0.2, dt)
    y = 0.0
    for _ in range(200):
        y = plant(pid.update(y, dt, setpoint=3.0))  # needs u = 3, has at most 1
    released = None
    iae = 0.0
    for k in range(1500):
        u = pid.update(y, dt, setpoint=0.5)
        if released is None and u < 1.0:
            released = k
        y = plant(u)
        iae += abs(0.5 - y) * dt
    return released, iae, y


def test_anti_windup_recovers_quickly_where_a_plain_integrator_winds_up():
    wound_release, wound_iae, _ = _windup_run("none")
    assert wound_release > 100  # 2 s of wind-up take over a second to unwind
    for mode in ("back_calculation", "conditional", "clamp"):
        release, iae, final = _windup_run(mode)
        assert release < wound_release / 4, (mode, release, wound_release)
        assert iae < wound_iae / 2, (mode, iae, wound_iae)
        assert final == pytest.approx(0.5, abs=1e-3), mode


def test_back_calculation_keeps_the_integrator_near_the_limit():
    pid = PID(1.0, 2.0, output_limits=(-1.0, 1.0), anti_windup="back_calculation")
    for _ in range(1000):
        pid.update(0.0, 0.01, setpoint=3.0)
    # tracking time Ti = kp/ki = 0.5 s: I settles where P + I - limit is balanced by the integration
    assert pid.integral < 1.0
    plain = PID(1.0, 2.0, output_limits=(-1.0, 1.0), anti_windup="none")
    for _ in range(1000):
        plain.update(0.0, 0.01, setpoint=3.0)
    assert plain.integral == pytest.approx(2.0 * 3.0 * 10.0)


def test_setpoint_weight_removes_the_proportional_kick():
    full, weighted = PID(2.0, 1.0, setpoint=0.0), PID(2.0, 1.0, setpoint=0.0, setpoint_weight=0.0)
    for pid in (full, weighted):
        pid.update(0.0, 0.01)
    assert full.update(0.0, 0.01, setpoint=1.0) == pytest.approx(2.0 + 0.01)
    assert weighted.update(0.0, 0.01, setpoint=1.0) == pytest.approx(0.01)  # only the integral moved


def test_bumpless_manual_to_auto_transfer():
    pid = PID(2.0, 1.0, 0.1, derivative_cutoff_hz=10, output_limits=(-5, 5))
    for k in range(20):
        pid.update(0.1 * k, 0.01, setpoint=1.0)
    pid.set_manual(0.7)
    for _ in range(20, 40):
        assert pid.update(0.1 * 20, 0.01) == 0.7 and pid.terms.manual
    d_before = pid.terms.d  # the filtered derivative of the earlier motion is still decaying
    pid.set_auto()
    u = pid.update(0.1 * 20, 0.01)  # same measurement: continues from 0.7 plus one integration step
    assert u == pytest.approx(0.7 + 1.0 * (1.0 - 2.0) * 0.01 + (pid.terms.d - d_before), abs=1e-12)


def test_gain_changes_between_cycles_are_bumpless():
    pid = PID(2.0, 1.0)
    for _ in range(10):
        u = pid.update(0.25, 0.01, setpoint=1.0)
    pid.set_gains(kp=5.0, ki=4.0)
    # Same error next cycle: the kp change is absorbed, only the new ki integrates.
    assert pid.update(0.25, 0.01) == pytest.approx(u + 4.0 * 0.75 * 0.01, abs=1e-12)
    assert pid.gains == (5.0, 4.0, 0.0)
    pid.kd = 0.3  # plain attribute change is allowed too
    pid.update(0.25, 0.01)
    assert pid.terms.d == 0.0  # no measurement change: no derivative


def test_guards_dt_and_non_finite_inputs():
    pid = PID(1.0, 1.0, 0.1)
    for bad_dt in (0.0, -0.01, float("nan"), float("inf")):
        with pytest.raises(EdgeValueError, match="dt_s"):
            pid.update(0.0, bad_dt)
    twin = PID(1.0, 1.0, 0.1)
    u = pid.update(0.2, 0.01, setpoint=1.0)
    twin.update(0.2, 0.01, setpoint=1.0)
    assert pid.update(float("nan"), 0.01) == u
    assert pid.update(0.3, 0.01, setpoint=float("inf")) == u
    assert pid.invalid_inputs == 2
    assert pid.update(0.3, 0.01) == twin.update(0.3, 0.01)  # the bad samples left no trace
    with pytest.raises(EdgeValueError):
        PID(float("nan"))
    with pytest.raises(EdgeValueError):
        PID(1.0, output_limits=(1.0, -1.0))
    with pytest.raises(EdgeValueError):
        PID(1.0, anti_windup="magic")


def test_terms_add_up_and_reset_clears_state():
    pid = PID(1.5, 0.7, 0.2, output_limits=(-0.5, 0.5))
    for k in range(30):
        pid.update(math.sin(k * 0.2), 0.01, setpoint=0.3, feedforward=0.05)
        t = pid.terms
        assert t.p + t.i + t.d + t.feedforward == pytest.approx(t.unsaturated)
        assert t.output == min(0.5, max(-0.5, t.unsaturated)) and t.saturated == (t.output != t.unsaturated)
    pid.reset()
    assert pid.integral == 0.0 and pid.output == 0.0 and pid.terms.p == 0.0


# -- cascade -------------------------------------------------------------------------------------


def test_cascade_wiring_divider_and_offset():
    outer = PID(0.5, 0.0, output_limits=(-0.2, 0.2), name="speed")
    inner = PID(10.0, name="angle")
    cas = CascadePID(outer, inner, outer_divider=3, inner_offset=0.01)
    u = cas.update(1.0, 0.8, 0.0, 0.01)
    assert cas.inner_setpoint == pytest.approx(0.01 + 0.5 * 0.2)
    assert u == pytest.approx(10.0 * cas.inner_setpoint)
    sp = cas.inner_setpoint
    cas.update(1.0, 0.0, 0.0, 0.01)
    cas.update(1.0, 0.0, 0.0, 0.01)
    assert cas.inner_setpoint == sp  # outer ran once per three updates
    cas.update(1.0, 0.0, 0.0, 0.01)
    assert cas.inner_setpoint == pytest.approx(0.01 + 0.2)  # saturated at the lean limit
    terms = cas.terms
    assert terms.inner_setpoint == cas.inner_setpoint and terms.outer.saturated


def test_cascade_balances_speed_through_a_lean_angle_on_a_linear_plant():
    """Speed v' = g*theta (leaning accelerates), angle theta' = (u - theta)/tau (motor moves the body).
    The outer loop must settle v at the setpoint with the lean back at zero."""
    dt, g, tau = 0.01, 9.81, 0.05
    outer = PID(0.05, 0.02, output_limits=(-0.15, 0.15), name="speed")
    inner = PID(3.0, 2.0, 0.02, derivative_cutoff_hz=20, output_limits=(-1, 1), name="angle")
    cas = CascadePID(outer, inner)
    v = theta = 0.0
    a = math.exp(-dt / tau)
    for _ in range(6000):
        u = cas.update(0.5, v, theta, dt)
        theta = a * theta + (1 - a) * u
        v += g * theta * dt
    assert v == pytest.approx(0.5, abs=1e-3)
    assert theta == pytest.approx(0.0, abs=1e-4)
    assert abs(cas.inner_setpoint) < 1e-3


def test_cascade_manual_mode_tracks_and_resumes_bumplessly():
    outer = PID(0.05, 0.02, output_limits=(-0.15, 0.15))
    inner = PID(3.0, 2.0, output_limits=(-1, 1))
    cas = CascadePID(outer, inner)
    for _ in range(10):
        cas.update(0.0, 0.0, 0.02, 0.01)
    cas.set_manual(0.0)
    for _ in range(10):
        assert cas.update(0.0, 0.0, 0.05, 0.01) == 0.0
    assert cas.inner_setpoint == pytest.approx(0.05)  # outer tracked the present angle
    cas.set_auto()
    u = cas.update(0.0, 0.0, 0.05, 0.01)
    assert abs(u) < 0.01  # no jump: resumes near the manual output
    cas.reset()
    assert cas.inner_setpoint == 0.0
