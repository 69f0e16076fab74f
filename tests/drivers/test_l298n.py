"""L298N driver on gpiozero mock pins: pin states for every command, reversal order from the ordered
pin log, clamping and break-away, stop on every exit path, the bridge's voltages and the encoders."""

from __future__ import annotations

import math
import os
import signal

import gpiozero
import pytest

from edge.drivers.l298n import L298N, MotorPair, WheelEncoder, stop_all, stop_on_signals
from edge.errors import EdgeValueError, InitialisationError
from hil_sim.clock import SimClock
from hil_sim.devices.gpio import L298NBridge, QuadratureEncoder, mock_pin_factory

IN1, IN2, ENA = "GPIO5", "GPIO6", "GPIO12"


@pytest.fixture
def factory():
    """gpiozero's mock factory with logged pins, swapped in as the default and restored after."""
    saved = gpiozero.Device.pin_factory
    f = mock_pin_factory()
    gpiozero.Device.pin_factory = f
    yield f
    f.reset()
    gpiozero.Device.pin_factory = saved


@pytest.fixture
def motor(factory):
    m = L298N(5, 6, 12, pwm_frequency_hz=2000)
    factory.event_log.clear()
    yield m
    m.close()


def levels(factory):
    return tuple(factory.pin(p).state for p in (IN1, IN2, ENA))


def test_setup_leaves_the_bridge_off_and_sets_the_pwm_frequency(factory):
    with L298N(5, 6, 12, pwm_frequency_hz=2000) as m:
        assert levels(factory) == (0, 0, 0.0) and m.mode == "coast"
        assert factory.pin(ENA).frequency == 2000
        assert factory.event_log.of() == []  # no pin ever went high while setting up


def test_forward_reverse_brake_coast_pin_states(motor, factory):
    motor.drive(0.5)
    assert levels(factory) == (1, 0, 0.5)
    motor.drive(-0.25)
    assert levels(factory) == (0, 1, 0.25)
    motor.brake()
    assert levels(factory) == (0, 0, 1.0) and motor.mode == "brake"
    motor.coast()
    assert levels(factory) == (0, 0, 0.0) and motor.mode == "coast"


def test_reversal_order_never_changes_direction_while_enabled(motor, factory):
    motor.drive(0.8)
    motor.drive(-0.8)
    motor.drive(0.3)
    motor.brake()
    motor.drive(-1.0)
    log = factory.event_log
    assert log.of() == [
        (IN1, 1.0), (ENA, 0.8),                               # forward
        (ENA, 0.0), (IN1, 0.0), (IN2, 1.0), (ENA, 0.8),       # reverse: off, IN1 low first, then IN2 high
        (ENA, 0.0), (IN2, 0.0), (IN1, 1.0), (ENA, 0.3),       # forward again
        (ENA, 0.0), (IN1, 0.0), (ENA, 1.0),                   # brake: both low, enabled
        (ENA, 0.0), (IN2, 1.0), (ENA, 1.0),                   # reverse from brake
    ]
    # gpiozero's own per-pin histories agree (they cannot order changes across pins, the log can)
    assert [st.state for st in factory.pin(ENA).states] == [0.0, 0.8, 0.0, 0.8, 0.0, 0.3, 0.0, 1.0, 0.0, 1.0]
    assert [bool(st.state) for st in factory.pin(IN2).states][-4:] == [False, True, False, True]
    # The invariant behind it, checked at every instant: no input changes while ENA is on, and
    # IN1 and IN2 are never both high.
    state = {IN1: 0.0, IN2: 0.0, ENA: 0.0}
    for pin, value in log.of(IN1, IN2, ENA):
        if pin in (IN1, IN2):
            assert state[ENA] == 0.0, "a direction input changed with the bridge enabled"
        state[pin] = value
        assert not (state[IN1] and state[IN2])


def test_same_direction_changes_only_the_duty(motor, factory):
    motor.drive(0.2)
    factory.event_log.clear()
    motor.drive(0.6)
    assert factory.event_log.of() == [(ENA, 0.6)]


def test_commands_are_clamped_and_breakaway_is_compensated(factory):
    with L298N(5, 6, 12, deadband=0.25, max_duty=0.9) as m:
        assert m.drive(5.0) == pytest.approx(0.9)
        assert m.drive(-3.0) == pytest.approx(-0.9)
        assert m.drive(0.01) == pytest.approx(0.25 + 0.65 * 0.01)
        assert factory.pin(ENA).state == pytest.approx(0.2565)
        assert m.drive(0.0) == 0.0 and m.mode == "coast"
    with L298N(5, 6, 12, zero="brake") as m:
        m.drive(0.5)
        m.drive(0.0)
        assert m.mode == "brake"


def test_nan_command_stops_the_motor_and_raises(motor, factory):
    motor.drive(0.7)
    with pytest.raises(EdgeValueError, match="NaN"):
        motor.drive(float("nan"))
    assert levels(factory) == (0, 0, 0.0)


def test_invert_swaps_the_direction(factory):
    with L298N(5, 6, 12, invert=True) as m:
        m.drive(0.5)
        assert levels(factory) == (0, 1, 0.5)


def test_bad_parameters_and_taken_pins_are_refused(factory):
    with pytest.raises(EdgeValueError):
        L298N(5, 6, 12, deadband=1.0)
    with pytest.raises(EdgeValueError):
        L298N(5, 6, 12, zero="float")
    with L298N(5, 6, 12):
        with pytest.raises(InitialisationError, match="IN1=5"):
            L298N(5, 6, 12)


def test_motor_stops_on_close_and_on_exception_and_close_is_idempotent(factory):
    with pytest.raises(RuntimeError):
        with L298N(5, 6, 12) as m:
            m.drive(0.9)
            raise RuntimeError("controller crashed")
    assert factory.pin(ENA).state == 0.0 and m.mode == "coast"
    m.close()
    m.coast()  # stopping a closed motor is a no-op, never an error on a failure path
    with pytest.raises(EdgeValueError, match="closed"):
        m.drive(0.1)


def test_stop_all_stops_every_open_motor(factory):
    a, b = L298N(5, 6, 12), L298N(20, 21, 13)
    a.drive(0.5)
    b.drive(-0.5)
    stop_all()
    assert a.mode == b.mode == "coast"
    pins = {p: factory.pin(p).state for p in (IN1, IN2, ENA, "GPIO20", "GPIO21", "GPIO13")}
    assert pins == dict.fromkeys(pins, 0)  # both bridges off: every input low, every enable at duty 0
    a.close()
    b.close()


@pytest.mark.parametrize("signum, raised", [(signal.SIGINT, KeyboardInterrupt), (signal.SIGTERM, SystemExit)])
def test_signals_stop_the_motors_then_interrupt(factory, signum, raised):
    previous = signal.getsignal(signum)
    with L298N(5, 6, 12) as m:
        with pytest.raises(raised):
            with stop_on_signals(m):
                m.drive(1.0)
                os.kill(os.getpid(), signum)
                for _ in range(1000):  # the handler runs between bytecodes
                    pass
        assert m.mode == "coast" and factory.pin(ENA).state == 0.0
    assert signal.getsignal(signum) is previous


def test_motor_pair_trims_each_side_and_stops_both_on_failure(factory):
    left, right = L298N(5, 6, 12, name="left"), L298N(20, 21, 13, name="right")
    with MotorPair(left, right, right_trim=0.9) as pair:
        pair.drive(0.5, 0.5)
        assert factory.pin(ENA).state == pytest.approx(0.5)
        assert factory.pin("GPIO13").state == pytest.approx(0.45)
        with pytest.raises(EdgeValueError):
            pair.drive(0.5, float("nan"))
        assert left.mode == right.mode == "coast"
        assert factory.pin(ENA).state == factory.pin("GPIO13").state == 0.0
        pair.brake()
        assert left.mode == right.mode == "brake"
    assert left.mode == right.mode == "coast"


# ---- the virtual side: bridge and encoders ---------------------------------------------------
def test_bridge_reports_signed_terminal_voltage_with_the_drop(motor, factory):
    seen = []
    bridge = L298NBridge(factory, {"left": (5, 6, 12)}, on_voltage=lambda side, v: seen.append((side, v)), supply_v=12.0, drop_v=1.8)
    motor.drive(0.5)
    assert bridge.update() == {"left": pytest.approx(0.5 * (12.0 - 1.8))}
    motor.drive(-1.0)
    bridge.update()
    assert seen[-1] == ("left", pytest.approx(-10.2)) and bridge.mode("left") == "reverse"
    motor.brake()
    assert bridge.voltage("left") == 0.0 and bridge.mode("left") == "brake"
    motor.coast()
    assert bridge.voltage("left") == 0.0 and bridge.mode("left") == "coast"


@pytest.mark.parametrize("turns", [2.5, -1.25, 0.001])
def test_gpiozero_rotary_encoder_counts_the_emitted_quadrature(factory, turns):
    angle = [0.3]  # the start angle counts as zero
    enc = WheelEncoder(17, 27, ppr=1050)
    emitter = QuadratureEncoder(factory, 17, 27, lambda: angle[0], ppr=1050)
    for k in range(1, 101):  # move in 100 steps, as a plant would between updates
        angle[0] = 0.3 + 2 * math.pi * turns * k / 100
        emitter.update()
    assert enc.steps == math.trunc(turns * 1050)
    assert enc.angle_rad == pytest.approx(2 * math.pi * turns, abs=2 * math.pi / 1050)
    enc.close()


def test_wheel_speed_from_encoder_on_the_sim_clock(factory):
    clock = SimClock()
    omega = 12.0  # rad/s
    enc = WheelEncoder(17, 27, ppr=1050, clock=clock)
    emitter = QuadratureEncoder(factory, 17, 27, lambda: omega * clock.now())
    emitter.attach(clock, 0.0005)
    enc.speed_rads()
    clock.sleep(0.5)
    assert enc.speed_rads() == pytest.approx(omega, rel=0.01)
    enc.close()


def test_closed_loop_bridge_to_first_order_motor_to_encoder(factory):
    """Voltage from the pins drives an analytic first-order motor (the seed's identified G(s)); the
    encoder edges it produces come back through gpiozero: speed settles at gain × voltage."""
    clock = SimClock()
    gain, tau = 0.004124 * 1000, 5.428 / 100  # scaled to settle in well under a second
    state = {"w": 0.0, "theta": 0.0, "v": 0.0}
    bridge = L298NBridge(factory, {"left": (5, 6, 12)}, per_side={"left": lambda v: state.__setitem__("v", v)})

    def plant_step(t):
        dt = 0.0005
        state["w"] += dt * (gain * state["v"] - state["w"]) / tau
        state["theta"] += dt * state["w"]

    motor = L298N(5, 6, 12, clock=clock)
    enc = WheelEncoder(17, 27, clock=clock)
    emitter = QuadratureEncoder(factory, 17, 27, lambda: state["theta"])
    clock.add_ticker(0.0005, bridge.update)
    clock.add_ticker(0.0005, plant_step)
    emitter.attach(clock, 0.0005)
    motor.drive(0.5)
    clock.sleep(0.5)
    enc.speed_rads()
    clock.sleep(0.2)
    assert enc.speed_rads() == pytest.approx(gain * 0.5 * (12.0 - 1.4), rel=0.02)
    motor.close()
    enc.close()
