"""GPIO at gpiozero's own mock layer: a pin factory whose pins log every level change in one ordered
history, an L298N bridge that turns the pin levels into motor terminal voltages for the plant, and a
quadrature encoder that drives the A/B input pins from the plant's wheel angle.

:func:`mock_pin_factory` returns gpiozero's ``MockFactory`` with ``LoggedMockPWMPin`` (a
``MockPWMPin`` that also appends ``(seq, t_s, pin, state)`` to ``factory.event_log``): gpiozero's own
per-pin ``states`` history cannot tell which of two pins changed first, the log can.

:class:`L298NBridge` models the L298N's truth table with PWM on ENA averaged over a period (the motor's
electrical time constant is much longer than a 1 kHz PWM period): drive gives ±duty × (supply_v −
drop_v), brake 0 V (terminals shorted), coast 0 V with ``mode() == "coast"`` (open circuit).
Not modelled: the bridge's current limit and thermal shutdown, the drop's dependence on current,
PWM ripple, and the sense resistor.

:class:`QuadratureEncoder` emits ``ppr`` full A/B cycles per wheel revolution (4 edges each), every
edge in order, so gpiozero's ``RotaryEncoder`` state machine counts exactly what a real encoder would
give at that resolution. Not modelled: contact bounce, missing edges at high speed, index pulse.

Example::

    factory = mock_pin_factory()
    motor = L298N(5, 6, 12, pin_factory=factory)
    bridge = L298NBridge(factory, {"left": (5, 6, 12)}, on_voltage=plant.set_voltage, supply_v=12.0)
    motor.drive(0.5); bridge.update()   # plant.set_voltage("left", 5.3)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Mapping

from gpiozero.pins.mock import MockFactory, MockPWMPin


@dataclass(frozen=True)
class PinEvent:
    seq: int
    t_s: float
    pin: str
    state: float


class PinEventLog:
    """An ordered history of pin level changes across all pins of one factory."""

    def __init__(self, clock: Any = None):
        self.clock = clock
        self.events: list[PinEvent] = []

    def record(self, pin: str, state: float) -> None:
        t_s = self.clock.now() if self.clock is not None else math.nan
        self.events.append(PinEvent(len(self.events), t_s, pin, float(state)))

    def clear(self) -> None:
        self.events.clear()

    def of(self, *pins: str) -> list[tuple[str, float]]:
        """``(pin, state)`` for the given pins (all pins if none), in order."""
        return [(e.pin, e.state) for e in self.events if not pins or e.pin in pins]


class LoggedMockPWMPin(MockPWMPin):
    """gpiozero's ``MockPWMPin`` that also records each change in its factory's ``event_log``."""

    def _change_state(self, value: Any) -> bool:
        changed = super()._change_state(value)
        log = getattr(self._factory, "event_log", None)
        if changed and log is not None:
            log.record(self._info.name, float(value))
        return changed


def mock_pin_factory(clock: Any = None) -> MockFactory:
    """A gpiozero ``MockFactory`` of :class:`LoggedMockPWMPin` with ``factory.event_log``. Pass it as
    ``pin_factory=`` (or set ``gpiozero.Device.pin_factory``)."""
    factory = MockFactory(pin_class=LoggedMockPWMPin)
    factory.event_log = PinEventLog(clock)
    return factory


def _pin_name(pin: int | str) -> str:
    return f"GPIO{pin}" if isinstance(pin, int) else str(pin)


class L298NBridge:
    """Reads the IN1/IN2/ENA mock pins of each motor side and reports terminal voltages.

    ``channels`` maps side name → (in1, in2, ena) pins. ``on_voltage(side, volts)`` is called by
    :meth:`update`, or give ``per_side={"left": fn, ...}`` callables ``fn(volts)``; ``with_coast``
    also passes ``coast=True/False`` to ``on_voltage`` (an open circuit for plants that model it).
    ``supply_v`` is the motor supply, ``drop_v`` the bridge's saturation drop (1.4 V specified for
    the WIP's module; the L298's datasheet gives 1.8–3.2 V total at 1 A).
    """

    def __init__(
        self,
        factory: MockFactory,
        channels: Mapping[str, tuple[int | str, int | str, int | str]],
        *,
        on_voltage: Callable[[str, float], None] | None = None,
        per_side: Mapping[str, Callable[[float], None]] | None = None,
        supply_v: float = 12.0,
        drop_v: float = 1.4,
        with_coast: bool = False,
    ):
        if drop_v < 0 or drop_v >= supply_v:
            raise ValueError(f"drop_v must be in [0, supply_v), got {drop_v} with supply_v={supply_v}")
        self.factory = factory
        self.channels = {side: tuple(factory.pin(_pin_name(p)) for p in pins) for side, pins in channels.items()}
        self.on_voltage = on_voltage
        self.per_side = dict(per_side or {})
        self.supply_v = float(supply_v)
        self.drop_v = float(drop_v)
        self.with_coast = bool(with_coast)

    def _levels(self, side: str) -> tuple[bool, bool, float]:
        in1, in2, ena = self.channels[side]
        duty = float(ena.state) if ena.function == "output" else 0.0
        return bool(in1.function == "output" and in1.state), bool(in2.function == "output" and in2.state), duty

    def mode(self, side: str) -> str:
        """``coast`` (ENA low), ``brake`` (IN1 = IN2), ``forward`` or ``reverse``."""
        in1, in2, duty = self._levels(side)
        if duty <= 0.0:
            return "coast"
        if in1 == in2:
            return "brake"
        return "forward" if in1 else "reverse"

    def voltage(self, side: str) -> float:
        """Mean signed terminal voltage in V (positive forward)."""
        in1, in2, duty = self._levels(side)
        if duty <= 0.0 or in1 == in2:
            return 0.0
        v = duty * (self.supply_v - self.drop_v)
        return v if in1 else -v

    def update(self, t_s: float | None = None) -> dict[str, float]:
        """Report every side's voltage to the plant; returns them. Use as a SimClock ticker."""
        volts = {side: self.voltage(side) for side in self.channels}
        for side, v in volts.items():
            if side in self.per_side:
                self.per_side[side](v)
            if self.on_voltage is not None:
                if self.with_coast:  # e.g. WipRobot.set_wheel_voltage(side, volts, coast=...)
                    self.on_voltage(side, v, coast=self.mode(side) == "coast")
                else:
                    self.on_voltage(side, v)
        return volts

    def attach(self, clock: Any, period_s: float = 0.001) -> int:
        return clock.add_ticker(period_s, self.update)


# (A value, B value) through one forward cycle; gpiozero's RotaryEncoder counts +1 per full cycle.
_QUADRATURE = ((0, 0), (1, 0), (1, 1), (0, 1))


class QuadratureEncoder:
    """Drives encoder pins ``a`` and ``b`` (inputs with pull-ups, active low, as gpiozero's
    ``RotaryEncoder`` sets them up) from ``wheel_angle_rad()``: ``ppr`` cycles per revolution, the
    angle at construction counting as zero. ``invert`` swaps the direction."""

    def __init__(self, factory: MockFactory, a: int | str, b: int | str, wheel_angle_rad: Callable[[], float], *, ppr: int = 1050, invert: bool = False):
        self.pin_a = factory.pin(_pin_name(a))
        self.pin_b = factory.pin(_pin_name(b))
        self.wheel_angle_rad = wheel_angle_rad
        self.ppr = int(ppr)
        self.sign = -1 if invert else 1
        self._origin_rad = float(wheel_angle_rad())
        self.phase = 0  # quarter-cycles emitted since the origin
        self.edges = 0

    def target_phase(self) -> int:
        turns = (float(self.wheel_angle_rad()) - self._origin_rad) / (2.0 * math.pi)
        return self.sign * math.floor(turns * self.ppr * 4 + 1e-9)

    def update(self, t_s: float | None = None) -> int:
        """Emit every edge between the last and the current angle; returns how many."""
        target = self.target_phase()
        n = 0
        while self.phase != target:
            self.phase += 1 if target > self.phase else -1
            a_val, b_val = _QUADRATURE[self.phase % 4]
            a_prev, b_prev = self.pin_a.state, self.pin_b.state
            a_level, b_level = not a_val, not b_val  # active low: value 1 = pin pulled low
            if a_level != a_prev:
                self.pin_a.drive_high() if a_level else self.pin_a.drive_low()
            if b_level != b_prev:
                self.pin_b.drive_high() if b_level else self.pin_b.drive_low()
            n += 1
        self.edges += n
        return n

    def attach(self, clock: Any, period_s: float = 0.0005) -> int:
        return clock.add_ticker(period_s, self.update)
