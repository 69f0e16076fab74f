"""PID with anti-windup, filtered derivative on measurement and bumpless transfer; a two-loop cascade.

:class:`PID` is the positional form ``u = P + I + D + feedforward``, clamped to ``output_limits``:

* ``P = kp · (b·r − y)`` — ``b`` is the setpoint weight (``setpoint_weight``, 1 = classic).
* ``I`` is stored as the integrated *term* ``Σ ki·e·dt`` (not Σe), so changing ``ki`` between cycles
  does not bump the output. Anti-windup: ``"back_calculation"`` (the saturation excess bleeds the
  integrator with gain ``tracking_gain``, default 1/√(Ti·Td), or 1/Ti for a PI), ``"conditional"``
  (stop integrating while saturated in the direction the error pushes), ``"clamp"`` (clamp the term
  to the output limits, as simple-pid does) or ``"none"``.
* ``D = −kd · dy/dt`` on the measurement (no kick on setpoint steps), low-pass filtered with time
  constant ``1/(2π·derivative_cutoff_hz)`` (backward Euler); ``None`` = unfiltered.

Manual mode (:meth:`PID.set_manual`) outputs a fixed value and keeps the integrator tracking it, so
returning to automatic is bumpless. A non-finite measurement or setpoint leaves the state untouched and
returns the previous output (counted in ``invalid_inputs``); ``dt_s <= 0`` raises.

In the cases simple-pid covers (no derivative filter, ``b = 1``, ``anti_windup="clamp"`` or no limits)
the outputs equal simple-pid's; ``tests/control/test_pid.py`` checks it.

Example::

    pid = PID(kp=2.0, ki=0.5, kd=0.1, output_limits=(-1, 1), derivative_cutoff_hz=20)
    u = pid.update(measurement=y, dt_s=0.01, setpoint=1.0)
    pid.terms.p, pid.terms.i, pid.terms.d            # for telemetry
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from edge.errors import EdgeValueError

__all__ = ["PID", "PIDTerms", "CascadePID", "CascadeTerms", "ANTI_WINDUP_MODES"]

ANTI_WINDUP_MODES = ("back_calculation", "conditional", "clamp", "none")
_isfinite = math.isfinite


@dataclass(frozen=True)
class PIDTerms:
    """The parts of the last output: ``p + i + d + feedforward = unsaturated``; ``output`` is it clamped."""

    p: float = 0.0
    i: float = 0.0
    d: float = 0.0
    feedforward: float = 0.0
    error: float = 0.0
    unsaturated: float = 0.0
    output: float = 0.0
    saturated: bool = False
    manual: bool = False


def _check_limits(limits) -> tuple[float, float]:
    if limits is None:
        return -math.inf, math.inf
    lo, hi = limits
    lo = -math.inf if lo is None else float(lo)
    hi = math.inf if hi is None else float(hi)
    if math.isnan(lo) or math.isnan(hi) or lo >= hi:
        raise EdgeValueError(f"output_limits must be (lower, upper) with lower < upper (None = unbounded), got {limits!r}")
    return lo, hi


class PID:
    """A PID controller for one loop; see the module docstring for the equations.

    Gains ``kp``, ``ki`` (1/s), ``kd`` (s) are plain attributes: change them between cycles, or use
    :meth:`set_gains` to keep a ``kp`` change bumpless. Negative gains make a reverse-acting loop.
    Units: ``u`` in the actuator's units, ``e`` in the measurement's, ``dt_s`` in seconds.
    """

    def __init__(
        self,
        kp: float,
        ki: float = 0.0,
        kd: float = 0.0,
        *,
        setpoint: float = 0.0,
        output_limits: tuple[float | None, float | None] | None = None,
        anti_windup: str = "back_calculation",
        tracking_gain: float | None = None,
        derivative_cutoff_hz: float | None = None,
        setpoint_weight: float = 1.0,
        name: str = "pid",
    ):
        for label, v in (("kp", kp), ("ki", ki), ("kd", kd), ("setpoint", setpoint), ("setpoint_weight", setpoint_weight)):
            if not _isfinite(v):
                raise EdgeValueError(f"{label} must be finite, got {v!r}")
        if anti_windup not in ANTI_WINDUP_MODES:
            raise EdgeValueError(f"anti_windup must be one of {ANTI_WINDUP_MODES}, got {anti_windup!r}")
        if tracking_gain is not None and not (tracking_gain > 0 and _isfinite(tracking_gain)):
            raise EdgeValueError(f"tracking_gain must be > 0 (1/s) or None for the default, got {tracking_gain!r}")
        if derivative_cutoff_hz is not None and not (derivative_cutoff_hz > 0 and _isfinite(derivative_cutoff_hz)):
            raise EdgeValueError(f"derivative_cutoff_hz must be > 0 Hz or None (unfiltered), got {derivative_cutoff_hz!r}")
        self.kp, self.ki, self.kd = float(kp), float(ki), float(kd)
        self.setpoint = float(setpoint)
        self.setpoint_weight = float(setpoint_weight)
        self.anti_windup = anti_windup
        self.tracking_gain = tracking_gain
        self.derivative_cutoff_hz = derivative_cutoff_hz
        self.name = name
        self._lo, self._hi = _check_limits(output_limits)
        self.invalid_inputs = 0
        self._manual: float | None = None
        self.reset()

    # -- configuration ------------------------------------------------------------------------

    @property
    def output_limits(self) -> tuple[float, float]:
        return self._lo, self._hi

    @output_limits.setter
    def output_limits(self, limits) -> None:
        self._lo, self._hi = _check_limits(limits)
        self._output = self._clamp(self._output)

    @property
    def gains(self) -> tuple[float, float, float]:
        return self.kp, self.ki, self.kd

    def set_gains(self, kp: float | None = None, ki: float | None = None, kd: float | None = None, *, bumpless: bool = True) -> None:
        """Change gains between cycles. With ``bumpless`` a ``kp`` change is absorbed into the
        integrator so the next output continues from the last one (for the last error)."""
        new = [self.kp if kp is None else float(kp), self.ki if ki is None else float(ki), self.kd if kd is None else float(kd)]
        if not all(map(_isfinite, new)):
            raise EdgeValueError(f"gains must be finite, got kp={kp!r} ki={ki!r} kd={kd!r}")
        if bumpless and self._last_y is not None and new[0] != self.kp:
            self._i += (self.kp - new[0]) * (self.setpoint_weight * self.setpoint - self._last_y)
        self.kp, self.ki, self.kd = new

    @property
    def integral(self) -> float:
        """The integral term's current value (output units)."""
        return self._i

    @property
    def terms(self) -> PIDTerms:
        """P, I, D and the output of the last update, for telemetry."""
        return self._terms

    @property
    def output(self) -> float:
        return self._output

    @property
    def manual(self) -> bool:
        return self._manual is not None

    # -- state --------------------------------------------------------------------------------

    def reset(self, integral: float = 0.0) -> None:
        """Forget the past: integrator set to ``integral``, derivative memory and last output cleared."""
        if not _isfinite(integral):
            raise EdgeValueError(f"integral must be finite, got {integral!r}")
        self._i = float(integral)
        self._d = 0.0
        self._last_y: float | None = None
        self._output = self._clamp(0.0) if self._manual is None else self._clamp(self._manual)
        self._terms = PIDTerms(output=self._output, manual=self._manual is not None)

    def set_manual(self, output: float) -> None:
        """Switch to (or stay in) manual: every update returns ``output`` (clamped) while the
        integrator tracks it, so :meth:`set_auto` is bumpless."""
        if not _isfinite(output):
            raise EdgeValueError(f"manual output must be finite, got {output!r}")
        self._manual = float(output)
        self._output = self._clamp(self._manual)

    def set_auto(self) -> None:
        """Back to automatic, continuing from the current output."""
        if self._manual is None:
            return
        t = self._terms
        self._i = self._output - t.p - t.d - t.feedforward
        self._manual = None

    # -- the update ---------------------------------------------------------------------------

    def _clamp(self, v: float) -> float:
        return self._lo if v < self._lo else self._hi if v > self._hi else v

    def update(self, measurement: float, dt_s: float, setpoint: float | None = None, feedforward: float = 0.0) -> float:
        """One control step: returns the output. ``setpoint`` (if given) replaces ``self.setpoint``."""
        if not (dt_s > 0 and _isfinite(dt_s)):
            raise EdgeValueError(f"{self.name}: dt_s must be a finite time step > 0 s, got {dt_s!r}")
        y = float(measurement)
        r = self.setpoint if setpoint is None else float(setpoint)
        ff = float(feedforward)
        if not (_isfinite(y) and _isfinite(r) and _isfinite(ff)):
            self.invalid_inputs += 1  # keep the state clean of NaN: hold the last output
            return self._output
        self.setpoint = r
        kp, ki, kd = self.kp, self.ki, self.kd
        e = r - y
        p = kp * (self.setpoint_weight * r - y)
        dy = 0.0 if self._last_y is None else y - self._last_y
        if self.derivative_cutoff_hz is None:
            d = -kd * dy / dt_s
        else:
            tf = 1.0 / (2.0 * math.pi * self.derivative_cutoff_hz)
            d = (tf * self._d - kd * dy) / (tf + dt_s)
        self._d = d
        self._last_y = y

        if self._manual is not None:
            u = self._clamp(self._manual)
            self._i = u - p - d - ff  # tracking: P+I+D+ff equals the manual output
            self._output = u
            self._terms = PIDTerms(p, self._i, d, ff, e, u, u, False, True)
            return u

        i = self._i + ki * e * dt_s
        mode = self.anti_windup
        if mode == "clamp":
            i = self._clamp(i)  # simple-pid's rule: the integral term never leaves the output limits
        v = p + i + d + ff
        u = self._clamp(v)
        if u != v and mode == "back_calculation" and ki != 0.0:
            # The output uses the tentative integral; the excess bleeds it for the next cycle.
            self._i = i + min(1.0, self._tracking_gain() * dt_s) * (u - v)
        else:
            if u != v and mode == "conditional":
                inc = ki * e * dt_s
                if (v > self._hi and inc > 0) or (v < self._lo and inc < 0):
                    i = self._i  # do not integrate further into saturation
                    v = p + i + d + ff
                    u = self._clamp(v)
            self._i = i
        self._output = u
        self._terms = PIDTerms(p, i, d, ff, e, v, u, u != v, False)
        return u

    __call__ = update

    def _tracking_gain(self) -> float:
        if self.tracking_gain is not None:
            return self.tracking_gain
        kp, ki, kd = abs(self.kp), abs(self.ki), abs(self.kd)
        if kp > 0 and ki > 0:
            ti = kp / ki
            return 1.0 / math.sqrt(ti * kd / kp) if kd > 0 else 1.0 / ti
        return math.inf  # no proportional part: reset the integrator to the limit at once

    def __repr__(self) -> str:
        return (
            f"PID({self.name!r}, kp={self.kp}, ki={self.ki}, kd={self.kd}, setpoint={self.setpoint}, "
            f"limits=({self._lo}, {self._hi}), anti_windup={self.anti_windup!r})"
        )


@dataclass(frozen=True)
class CascadeTerms:
    """The outer loop's terms, the inner setpoint it produced, and the inner loop's terms."""

    outer: PIDTerms
    inner_setpoint: float
    inner: PIDTerms


class CascadePID:
    """Two PIDs in cascade: the outer loop's output is the inner loop's setpoint.

    For the balancing robot: outer = speed loop (measurement: wheel speed, output: lean-angle setpoint
    in rad, limited to a safe lean by its ``output_limits``), inner = angle loop (measurement: the
    estimated lean angle, output: motor command). ``inner_offset`` is added to the outer output (the
    lean angle at which the robot balances, a trim). ``outer_divider`` runs the outer loop every N-th
    update with the accumulated dt, as the slower loop often is. Break-away / dead-band compensation
    belongs to the motor driver, not here.

    Example::

        speed = PID(0.05, 0.01, output_limits=(-0.2, 0.2), name="speed")
        angle = PID(-30.0, -5.0, -0.8, output_limits=(-1, 1), derivative_cutoff_hz=30, name="angle")
        motor_cmd = CascadePID(speed, angle).update(0.0, speed_m_s, angle_rad, dt_s=0.01)
    """

    def __init__(self, outer: PID, inner: PID, *, outer_divider: int = 1, inner_offset: float = 0.0):
        if not isinstance(outer_divider, int) or outer_divider < 1:
            raise EdgeValueError(f"outer_divider must be an integer >= 1, got {outer_divider!r}")
        if not _isfinite(inner_offset):
            raise EdgeValueError(f"inner_offset must be finite, got {inner_offset!r}")
        self.outer, self.inner = outer, inner
        self.outer_divider = outer_divider
        self.inner_offset = float(inner_offset)
        self._count = 0
        self._outer_dt = 0.0
        self._inner_setpoint = self.inner_offset + outer.output

    @property
    def inner_setpoint(self) -> float:
        """The inner loop's current setpoint (e.g. the lean-angle setpoint in rad)."""
        return self._inner_setpoint

    @property
    def terms(self) -> CascadeTerms:
        return CascadeTerms(self.outer.terms, self._inner_setpoint, self.inner.terms)

    def update(self, setpoint: float, outer_measurement: float, inner_measurement: float, dt_s: float) -> float:
        """One step: ``setpoint`` for the outer loop (e.g. speed in m/s), its measurement, the inner
        loop's measurement (e.g. angle in rad), ``dt_s`` in seconds. Returns the inner output."""
        if not (dt_s > 0 and _isfinite(dt_s)):
            raise EdgeValueError(f"cascade: dt_s must be a finite time step > 0 s, got {dt_s!r}")
        self._outer_dt += dt_s
        if self._count == 0:  # the outer loop runs on the first update and every outer_divider-th after
            if self.inner.manual and _isfinite(inner_measurement):
                # Track: resuming automatic mode starts from "hold the present angle".
                self.outer.set_manual(inner_measurement - self.inner_offset)
            self._inner_setpoint = self.inner_offset + self.outer.update(outer_measurement, self._outer_dt, setpoint)
            self._outer_dt = 0.0
        self._count = (self._count + 1) % self.outer_divider
        return self.inner.update(inner_measurement, dt_s, self._inner_setpoint)

    __call__ = update

    def set_manual(self, output: float) -> None:
        """Drive the actuator directly; both loops track so :meth:`set_auto` is bumpless."""
        self.inner.set_manual(output)

    def set_auto(self) -> None:
        self.outer.set_auto()
        self.inner.set_auto()

    def reset(self) -> None:
        """Reset both loops (e.g. after a failsafe event, before control resumes)."""
        self.outer.reset()
        self.inner.reset()
        self._count = 0
        self._outer_dt = 0.0
        self._inner_setpoint = self.inner_offset + self.outer.output
