"""L298N dual H-bridge motor driver through gpiozero, and wheel encoders through gpiozero.

One :class:`L298N` drives one channel: IN1 and IN2 (digital) choose the direction, ENA (PWM) sets
the duty. L298N truth table (ST datasheet): ENA low → free-running stop (coast); ENA high with
IN1 ≠ IN2 → forward/reverse; ENA high with IN1 = IN2 → fast stop (brake, both low-side switches on).

Commands are signed in [-1, 1] and clamped; a NaN command stops the motor and raises. Break-away
(deadband) compensation maps any non-zero command onto [deadband, 1] of duty, because a geared DC
motor does not move below its break-away voltage (adding it worked better than more gain on the WIP
robot). A direction change never drives both ways at once: ENA goes to 0 first, then the input that
was high goes low, then the other goes high, then ENA takes the new duty.

Motors stop on ``close()``, on an exception leaving the ``with`` block, at interpreter exit, and on
SIGINT/SIGTERM inside :func:`stop_on_signals`.

Wiring (Pi, one channel): ENA → GPIO12 (hardware-PWM capable; remove the ENA jumper), IN1 → GPIO5,
IN2 → GPIO6, L298N GND → Pi GND, 12 V → the motor supply. Encoder A/B → GPIO17/GPIO27 (3.3 V pull-ups).

Example::

    with stop_on_signals(), MotorPair(L298N(5, 6, 12), L298N(20, 21, 13), right_trim=0.97) as motors:
        motors.drive(0.4, 0.4)     # both forward at 40 % of the span above break-away
        motors.brake()
"""

from __future__ import annotations

import atexit
import contextlib
import math
import signal
import threading
import warnings
import weakref
from typing import Any, Iterator

from edge.clock import Clock, MonotonicClock
from edge.errors import EdgeValueError, InitialisationError, import_optional
from edge.lifecycle import Closing, close_quietly

_OPEN_MOTORS: "weakref.WeakSet[L298N]" = weakref.WeakSet()


def stop_all() -> None:
    """Stop (coast) every open L298N channel. Never raises: it runs on failure paths."""
    for motor in list(_OPEN_MOTORS):
        try:
            motor.coast()
        except Exception:  # a motor whose pins already failed cannot be stopped harder than this
            pass


atexit.register(stop_all)


def _gpiozero() -> Any:
    return import_optional("gpiozero", "gpiozero", "drivers")


class L298N(Closing):
    """One L298N channel on gpiozero pins ``in1``, ``in2``, ``ena`` (BCM numbers or names).

    ``pwm_frequency_hz`` is ENA's PWM frequency; ``deadband`` the break-away duty in [0, 1);
    ``max_duty`` caps the duty (e.g. to run a 6 V motor from 12 V); ``invert`` swaps directions for a
    motor mounted mirrored; ``zero`` is what a command of 0 does (``"coast"`` or ``"brake"``);
    ``reversal_delay_s`` waits with ENA off before a reversal (lets the current decay through the
    diodes) on ``clock``.
    """

    def __init__(
        self,
        in1: int | str,
        in2: int | str,
        ena: int | str,
        *,
        pin_factory: Any = None,
        pwm_frequency_hz: float = 1000.0,
        deadband: float = 0.0,
        max_duty: float = 1.0,
        invert: bool = False,
        zero: str = "coast",
        reversal_delay_s: float = 0.0,
        clock: Clock | None = None,
        name: str = "motor",
    ):
        self._in1 = self._in2 = self._ena = None
        if not 0.0 <= deadband < 1.0:
            raise EdgeValueError(f"deadband must be a duty in [0, 1), got {deadband}")
        if not deadband < max_duty <= 1.0:
            raise EdgeValueError(f"max_duty must be in (deadband, 1], got {max_duty}")
        if zero not in ("coast", "brake"):
            raise EdgeValueError(f"zero must be 'coast' or 'brake', got {zero!r}")
        if pwm_frequency_hz <= 0:
            raise EdgeValueError(f"pwm_frequency_hz must be > 0, got {pwm_frequency_hz}")
        self.name = name
        self.deadband = float(deadband)
        self.max_duty = float(max_duty)
        self.invert = bool(invert)
        self.zero = zero
        self.reversal_delay_s = float(reversal_delay_s)
        self.clock = clock if clock is not None else MonotonicClock()
        self.command = 0.0
        self.mode = "coast"  # coast | brake | forward | reverse
        self._lock = threading.Lock()
        gz = _gpiozero()
        try:
            # ENA first and off, so the inputs never see an enabled bridge while they are set up.
            self._ena = gz.PWMOutputDevice(ena, frequency=pwm_frequency_hz, initial_value=0, pin_factory=pin_factory)
            self._in1 = gz.DigitalOutputDevice(in1, initial_value=False, pin_factory=pin_factory)
            self._in2 = gz.DigitalOutputDevice(in2, initial_value=False, pin_factory=pin_factory)
        except Exception as exc:
            self.close()
            raise InitialisationError(
                f"L298N {name}: cannot claim pins IN1={in1}, IN2={in2}, ENA={ena} ({exc}); check that no "
                "other process uses them and that ENA is a PWM-capable pin"
            ) from exc
        _OPEN_MOTORS.add(self)

    # ---- commands ----------------------------------------------------------------------------
    def drive(self, command: float) -> float:
        """Drive at a signed command in [-1, 1] (clamped). Returns the duty applied (signed)."""
        command = float(command)
        if math.isnan(command):
            self.coast()
            raise EdgeValueError(f"L298N {self.name}: command is NaN; the motor was stopped. Expected a number in [-1, 1]")
        command = max(-1.0, min(1.0, command))
        self.command = command
        if command == 0.0:
            self.brake() if self.zero == "brake" else self.coast()
            return 0.0
        duty = self.deadband + (self.max_duty - self.deadband) * abs(command)
        forward = (command > 0) != self.invert
        self._apply("forward" if forward else "reverse", duty)
        return math.copysign(duty, command)

    @property
    def value(self) -> float:
        """The last command in [-1, 1] (0 after brake/coast)."""
        return self.command

    @value.setter
    def value(self, command: float) -> None:
        self.drive(command)

    def brake(self) -> None:
        """Fast stop: ENA high with IN1 = IN2 = low (the motor's terminals shorted)."""
        self.command = 0.0
        self._apply("brake", 1.0)

    def coast(self) -> None:
        """Free-running stop: ENA low, then both inputs low."""
        self.command = 0.0
        self._apply("coast", 0.0)

    stop = coast

    def _apply(self, mode: str, duty: float) -> None:
        if self._ena is None:
            if mode == "coast":
                return  # closed: already de-energised
            raise EdgeValueError(f"L298N {self.name} is closed; open a new one")
        with self._lock:
            if mode == self.mode:
                self._ena.value = duty
                return
            # De-energise before touching the direction inputs.
            self._ena.value = 0.0
            if mode in ("forward", "reverse") and self.mode in ("forward", "reverse") and self.reversal_delay_s > 0:
                self.clock.sleep(self.reversal_delay_s)
            high, low = {"forward": (self._in1, self._in2), "reverse": (self._in2, self._in1)}.get(mode, (None, None))
            if high is None:  # brake and coast: both inputs low
                self._in1.off()
                self._in2.off()
            else:
                low.off()  # the input that was high goes low first ...
                high.on()  # ... then the other one goes high
            self.mode = mode
            self._ena.value = duty

    # ---- lifecycle ---------------------------------------------------------------------------
    def close(self) -> None:
        """Coast, then release the pins. Safe to call twice."""
        try:
            if self._ena is not None and self._in1 is not None and self._in2 is not None:
                self.coast()
        finally:
            pins = (self._ena, self._in1, self._in2)
            self._ena = self._in1 = self._in2 = None
            close_quietly(*pins)
            _OPEN_MOTORS.discard(self)

    def __del__(self) -> None:
        # At most warn (gpiozero releases the pins itself); never raise, even at interpreter shutdown.
        if getattr(self, "_ena", None) is not None:
            try:
                warnings.warn(f"L298N {self.name} was not closed; call close() or use it as a context manager", ResourceWarning, stacklevel=2)
            except Exception:
                pass

    def __repr__(self) -> str:
        return f"L298N({self.name}, mode={self.mode}, command={self.command:+.3f})"


class MotorPair(Closing):
    """Two L298N channels driven together, with a per-side trim (multiplier on the command) to
    equalise mismatched motors. ``close()`` closes both; any exception in the ``with`` block stops both."""

    def __init__(self, left: L298N, right: L298N, *, left_trim: float = 1.0, right_trim: float = 1.0):
        for trim in (left_trim, right_trim):
            if not 0.0 < trim <= 1.5:
                raise EdgeValueError(f"trim must be in (0, 1.5], got {trim}")
        self.left = left
        self.right = right
        self.left_trim = float(left_trim)
        self.right_trim = float(right_trim)

    def drive(self, left: float, right: float) -> tuple[float, float]:
        """Drive each side with a signed command in [-1, 1] (trim applied, then clamped). If either
        side fails, both are stopped before the error propagates."""
        try:
            return self.left.drive(left * self.left_trim), self.right.drive(right * self.right_trim)
        except BaseException:
            self.coast()
            raise

    def brake(self) -> None:
        self.left.brake()
        self.right.brake()

    def coast(self) -> None:
        for motor in (self.left, self.right):
            try:
                motor.coast()
            except Exception:
                pass

    stop = coast

    def close(self) -> None:
        try:
            self.left.close()
        finally:
            self.right.close()


@contextlib.contextmanager
def stop_on_signals(*motors: Any, signals: tuple[int, ...] = (signal.SIGINT, signal.SIGTERM)) -> Iterator[None]:
    """Within the block, SIGINT/SIGTERM stop the given motors (every open L298N if none are given)
    before the previous handler runs (KeyboardInterrupt for SIGINT, the default exit for SIGTERM).
    Must be entered from the main thread; the previous handlers are restored on exit."""

    def handler(signum: int, frame: Any) -> None:
        if motors:
            for m in motors:
                with contextlib.suppress(Exception):
                    m.stop()
        else:
            stop_all()
        previous = saved.get(signum)
        if callable(previous):
            previous(signum, frame)
        elif signum == signal.SIGINT:
            raise KeyboardInterrupt
        else:
            raise SystemExit(128 + signum)

    saved = {s: signal.getsignal(s) for s in signals}
    for s in signals:
        signal.signal(s, handler)
    try:
        yield
    finally:
        for s, previous in saved.items():
            signal.signal(s, previous if previous is not None else signal.SIG_DFL)


class WheelEncoder(Closing):
    """A quadrature wheel encoder read by gpiozero's ``RotaryEncoder`` (one step per full A/B cycle).

    ``ppr`` is full cycles per wheel revolution (1050 for the robot: 3 ppr hall sensor × 350:1 gear).
    ``angle_rad`` is the wheel angle since construction; ``speed_rads()`` the mean speed since its
    previous call on ``clock``.
    """

    def __init__(self, a: int | str, b: int | str, *, ppr: int = 1050, invert: bool = False, pin_factory: Any = None, clock: Clock | None = None):
        self._encoder = None
        if ppr <= 0:
            raise EdgeValueError(f"ppr must be > 0, got {ppr}")
        self.ppr = int(ppr)
        self.sign = -1.0 if invert else 1.0
        self.clock = clock if clock is not None else MonotonicClock()
        gz = _gpiozero()
        try:
            self._encoder = gz.RotaryEncoder(a, b, max_steps=0, pin_factory=pin_factory)
        except Exception as exc:
            raise InitialisationError(f"wheel encoder on A={a}, B={b}: cannot claim the pins ({exc})") from exc
        self._last_steps = 0
        self._last_t_s = self.clock.now()

    @property
    def steps(self) -> int:
        return int(self._encoder.steps) if self._encoder is not None else self._last_steps

    @property
    def angle_rad(self) -> float:
        return self.sign * self.steps * 2.0 * math.pi / self.ppr

    def speed_rads(self) -> float:
        """Mean wheel speed in rad/s since the previous call (0 on the first call in the same instant)."""
        steps, t_s = self.steps, self.clock.now()
        dt = t_s - self._last_t_s
        speed = self.sign * (steps - self._last_steps) * 2.0 * math.pi / self.ppr / dt if dt > 0 else 0.0
        self._last_steps, self._last_t_s = steps, t_s
        return speed

    def close(self) -> None:
        enc, self._encoder = self._encoder, None
        if enc is not None:
            self._last_steps = int(enc.steps)
            enc.close()

