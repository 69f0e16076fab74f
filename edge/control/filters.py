"""Filters for the control loop: first-order low-pass, complementary tilt filter, two-state Kalman filter.

* :class:`LowPassFilter` — ``y += α·(x − y)`` with ``α = 1 − exp(−2π·f_c/f_s)`` (:func:`lowpass_alpha`),
  the exact discretisation of a first-order RC filter for a sampled step, so the filter's step
  response equals the analogue ``1 − exp(−t/RC)`` at the sample instants.
* :class:`WeightedAverage` — an exponential moving average normalised by its weight (``s/w`` with
  ``s ← d·s + (1 − d)·x``, ``w ← d·w + (1 − d)``), so the first samples after a start are not pulled
  towards 0 as a low-pass started at 0 would be.
* :class:`ComplementaryFilter` — IMU tilt: integrate the gyro (high-passed) and blend in the
  accelerometer angle (low-passed) with time constant τ: ``θ = a·(θ + ω·dt) + (1 − a)·θ_acc``,
  ``a = τ/(τ + dt)``.
* :class:`AngleKalmanFilter` — states (angle, gyro bias), input the gyro rate, measurement an angle
  (accelerometer tilt or the camera model's estimate). A measurement may arrive late: give its
  capture time and the filter rewinds to that instant, applies it, and replays the gyro samples
  since, which is exactly the estimate an on-time measurement would have given.

Non-finite inputs never enter a filter's state: they are skipped and counted in ``rejected``.

Example::

    kf = AngleKalmanFilter(q_angle=1e-3, q_bias=3e-3, r_angle=3e-2)
    kf.predict(gyro_rad_s, dt_s=0.01)                 # every control cycle
    kf.update(camera_angle_rad, t_s=frame_time_s)     # when a (delayed) camera angle arrives
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from edge.errors import EdgeValueError

__all__ = ["lowpass_alpha", "LowPassFilter", "WeightedAverage", "ComplementaryFilter", "accel_tilt_rad",
           "AngleKalmanFilter"]

_isfinite = math.isfinite


def lowpass_alpha(cutoff_hz: float, sample_rate_hz: float) -> float:
    """Smoothing factor α of a first-order low-pass with cutoff ``cutoff_hz`` sampled at
    ``sample_rate_hz``: ``1 − exp(−2π·f_c/f_s)``. (The textbook ``dt/(RC + dt)`` is its first-order
    approximation; both tend to ``2π·f_c/f_s`` when the cutoff is far below the sample rate.)"""
    if not (cutoff_hz > 0 and _isfinite(cutoff_hz)):
        raise EdgeValueError(f"cutoff_hz must be a finite frequency > 0 Hz, got {cutoff_hz!r}")
    if not (sample_rate_hz > 0 and _isfinite(sample_rate_hz)):
        raise EdgeValueError(f"sample_rate_hz must be a finite rate > 0 Hz, got {sample_rate_hz!r}")
    return 1.0 - math.exp(-2.0 * math.pi * cutoff_hz / sample_rate_hz)


class LowPassFilter:
    """First-order low-pass ``y += α·(x − y)``, for a scalar or a numpy array of channels.

    Give ``cutoff_hz`` and ``sample_rate_hz``, or ``alpha`` in (0, 1]. The first sample initialises
    the output (no start-up transient) unless ``initial`` is given.

    Example::

        lp = LowPassFilter(cutoff_hz=5.0, sample_rate_hz=100.0)
        smooth = lp.update(raw)
    """

    def __init__(self, cutoff_hz: float | None = None, sample_rate_hz: float | None = None, *, alpha: float | None = None, initial=None):
        if alpha is None:
            if cutoff_hz is None or sample_rate_hz is None:
                raise EdgeValueError("LowPassFilter needs cutoff_hz and sample_rate_hz, or alpha")
            alpha = lowpass_alpha(cutoff_hz, sample_rate_hz)
        elif cutoff_hz is not None or sample_rate_hz is not None:
            raise EdgeValueError("give either alpha or cutoff_hz + sample_rate_hz, not both")
        if not 0.0 < alpha <= 1.0:
            raise EdgeValueError(f"alpha must be in (0, 1], got {alpha!r}")
        self.alpha = float(alpha)
        self.rejected = 0
        self._initial = initial
        self.reset(initial)

    def reset(self, initial=None) -> None:
        """Forget the state; the next sample (or ``initial``) becomes the output."""
        self._y = None if initial is None else (np.array(initial, dtype=float) if np.ndim(initial) else float(initial))

    @property
    def value(self):
        """The current output (None before the first sample)."""
        return self._y

    def update(self, x):
        """Filter one sample (scalar or array); returns the new output."""
        if np.ndim(x):
            xa = np.asarray(x, dtype=float)
            ok = np.isfinite(xa)
            if self._y is None:
                if not ok.all():
                    self.rejected += 1
                    return None
                self._y = xa.copy()
            else:
                if not ok.all():
                    self.rejected += 1
                self._y = np.where(ok, self._y + self.alpha * (np.where(ok, xa, 0.0) - self._y), self._y)
            return self._y
        xf = float(x)
        if not _isfinite(xf):
            self.rejected += 1
            return self._y
        if self._y is None:
            self._y = xf
        else:
            self._y += self.alpha * (xf - self._y)
        return self._y

    __call__ = update


class WeightedAverage:
    """Causal exponential average with time constant ``time_constant_s`` over samples ``dt_s`` apart,
    normalised by its weight (see the module docstring); :attr:`value` is NaN before the first sample.
    The caller decides what a non-finite sample means (it enters the sums as it is)."""

    def __init__(self, time_constant_s: float, dt_s: float):
        if not (_isfinite(time_constant_s) and time_constant_s > 0 and _isfinite(dt_s) and dt_s > 0):
            raise EdgeValueError(f"WeightedAverage needs a time constant and a step > 0 s, got {time_constant_s!r} "
                                 f"and {dt_s!r}")
        self.decay = math.exp(-dt_s / time_constant_s)
        self.reset()

    def reset(self) -> None:
        """Forget every sample."""
        self._sum = self._weight = 0.0

    def update(self, x: float) -> None:
        self._sum = self.decay * self._sum + (1.0 - self.decay) * x
        self._weight = self.decay * self._weight + (1.0 - self.decay)

    @property
    def value(self) -> float:
        return self._sum / self._weight if self._weight > 0 else math.nan


def accel_tilt_rad(a_along: float, a_up: float) -> float:
    """Tilt from the accelerometer at rest: ``atan2(a_along, a_up)`` in rad, where ``a_up`` is the axis
    that reads +g when upright and ``a_along`` the axis in the tilt direction. Which chip axes these are,
    and the sign, depend on how the MPU-6050 is mounted: negate ``a_along`` if the angle comes out reversed."""
    return math.atan2(a_along, a_up)


class ComplementaryFilter:
    """Tilt angle from a gyro rate (rad/s) and an accelerometer angle (rad).

    ``time_constant_s`` τ: below 1/(2πτ) the accelerometer wins, above it the gyro. With ``alpha``
    instead, the blend is fixed per sample whatever ``dt_s`` is. The first update starts from the
    accelerometer angle unless ``initial_angle_rad`` is given.

    Example::

        cf = ComplementaryFilter(time_constant_s=0.5)
        angle_rad = cf.update(gyro_y_rad_s, accel_tilt_rad(ax, az), dt_s=0.01)
    """

    def __init__(self, time_constant_s: float | None = 0.5, *, alpha: float | None = None, initial_angle_rad: float | None = None):
        if alpha is not None:
            if not 0.0 <= alpha < 1.0:
                raise EdgeValueError(f"alpha must be in [0, 1), got {alpha!r}")
            time_constant_s = None
        elif not (time_constant_s is not None and time_constant_s > 0 and _isfinite(time_constant_s)):
            raise EdgeValueError(f"time_constant_s must be > 0 s (or give alpha), got {time_constant_s!r}")
        self.time_constant_s = time_constant_s
        self.alpha = alpha
        self.rejected = 0
        self.angle_rad: float | None = None if initial_angle_rad is None else float(initial_angle_rad)

    def reset(self, angle_rad: float | None = None) -> None:
        self.angle_rad = angle_rad

    def update(self, gyro_rate_rad_s: float, accel_angle_rad: float, dt_s: float) -> float | None:
        """One sample; returns the angle in rad."""
        if not (dt_s > 0 and _isfinite(dt_s)):
            raise EdgeValueError(f"dt_s must be a finite time step > 0 s, got {dt_s!r}")
        g, a = float(gyro_rate_rad_s), float(accel_angle_rad)
        g_ok, a_ok = _isfinite(g), _isfinite(a)
        if not (g_ok and a_ok):
            self.rejected += 1
        if self.angle_rad is None:
            if a_ok:
                self.angle_rad = a
            return self.angle_rad
        k = self.alpha if self.alpha is not None else self.time_constant_s / (self.time_constant_s + dt_s)
        predicted = self.angle_rad + g * dt_s if g_ok else self.angle_rad
        self.angle_rad = k * predicted + (1.0 - k) * a if a_ok else predicted
        return self.angle_rad

    __call__ = update


class AngleKalmanFilter:
    """Two-state Kalman filter: x = (angle rad, gyro bias rad/s); input the gyro rate; measurement an angle.

    Model (``dt`` per :meth:`predict`): ``angle += (gyro − bias)·dt``, bias a random walk;
    ``F = [[1, −dt], [0, 1]]``, ``B = [dt, 0]``, ``Q = diag(q_angle, q_bias)·dt``, ``H = [1, 0]``,
    ``R = r_angle`` (rad², per measurement overridable). ``q_angle``/``q_bias`` are variance rates
    (rad²/s, rad²/s³). Initial covariance ``diag(initial_variance)``.

    Delayed measurements: :meth:`update` with ``t_s`` (the filter's own time axis: ``t0_s`` plus the
    sum of ``dt`` so far; or pass ``t_s`` to :meth:`predict` to use the clock's times) older than now
    rewinds to the last step at or before ``t_s``, applies it there, and replays the stored gyro
    samples and measurements since. ``history`` steps are kept; an older measurement is dropped and
    counted in ``dropped``.

    Example::

        kf = AngleKalmanFilter()
        for gyro, dt in samples: kf.predict(gyro, dt)
        kf.update(0.05, t_s=kf.t_s - 0.03)       # a camera angle captured 30 ms ago
    """

    def __init__(
        self,
        q_angle: float = 0.001,
        q_bias: float = 0.003,
        r_angle: float = 0.03,
        *,
        angle_rad: float = 0.0,
        bias_rad_s: float = 0.0,
        initial_variance: tuple[float, float] = (1.0, 0.1),
        history: int = 128,
        t0_s: float = 0.0,
    ):
        for label, v in (("q_angle", q_angle), ("q_bias", q_bias), ("r_angle", r_angle)):
            if not (v >= 0 and _isfinite(v)):
                raise EdgeValueError(f"{label} must be a finite variance >= 0, got {v!r}")
        if r_angle <= 0:
            raise EdgeValueError(f"r_angle must be > 0 rad^2, got {r_angle!r}")
        if history < 1:
            raise EdgeValueError(f"history must be >= 1 step, got {history}")
        self.q_angle, self.q_bias, self.r_angle = float(q_angle), float(q_bias), float(r_angle)
        self.rejected = 0
        self.dropped = 0
        self.replayed_steps = 0
        self._x0, self._x1 = float(angle_rad), float(bias_rad_s)
        self._p00, self._p01, self._p11 = float(initial_variance[0]), 0.0, float(initial_variance[1])
        self.t_s = float(t0_s)
        self.rate_rad_s = 0.0
        # Each entry: [t_s, gyro, dt, x0, x1, p00, p01, p11, [(z, r), ...]] -- the posterior at t_s.
        self._hist: deque = deque(maxlen=int(history) + 1)
        self._hist.append([self.t_s, 0.0, 0.0, self._x0, self._x1, self._p00, self._p01, self._p11, []])

    # -- state -------------------------------------------------------------------------------

    @property
    def angle_rad(self) -> float:
        return self._x0

    @property
    def bias_rad_s(self) -> float:
        return self._x1

    @property
    def x(self) -> np.ndarray:
        return np.array([self._x0, self._x1])

    @property
    def P(self) -> np.ndarray:
        return np.array([[self._p00, self._p01], [self._p01, self._p11]])

    # -- the two primitive steps on the live state --------------------------------------------

    def _predict(self, gyro: float, dt: float) -> None:
        rate = gyro - self._x1
        self.rate_rad_s = rate
        self._x0 += dt * rate
        p00, p01, p11 = self._p00, self._p01, self._p11
        self._p00 = p00 + dt * (dt * p11 - 2.0 * p01 + self.q_angle)
        self._p01 = p01 - dt * p11
        self._p11 = p11 + self.q_bias * dt

    def _update(self, z: float, r: float) -> None:
        p00, p01, p11 = self._p00, self._p01, self._p11
        s = p00 + r
        k0, k1 = p00 / s, p01 / s
        innov = z - self._x0
        self._x0 += k0 * innov
        self._x1 += k1 * innov
        self._p00 = p00 - k0 * p00
        self._p01 = p01 - k0 * p01
        self._p11 = p11 - k1 * p01

    def _store(self, entry: list) -> None:
        entry[3:8] = (self._x0, self._x1, self._p00, self._p01, self._p11)

    # -- public API ----------------------------------------------------------------------------

    def predict(self, gyro_rate_rad_s: float, dt_s: float, t_s: float | None = None) -> float:
        """Propagate by ``dt_s`` seconds with the gyro rate; returns the angle. ``t_s`` (optional) is
        the time this step ends at on the caller's clock, else ``t_s + dt_s``."""
        if not (dt_s > 0 and _isfinite(dt_s)):
            raise EdgeValueError(f"dt_s must be a finite time step > 0 s, got {dt_s!r}")
        g = float(gyro_rate_rad_s)
        if not _isfinite(g):
            self.rejected += 1
            g = self._x1  # no rate information: hold the angle, let the covariance grow
        self._predict(g, dt_s)
        self.t_s = self.t_s + dt_s if t_s is None else float(t_s)
        self._hist.append([self.t_s, g, dt_s, self._x0, self._x1, self._p00, self._p01, self._p11, []])
        return self._x0

    def update(self, angle_rad: float, r: float | None = None, t_s: float | None = None) -> bool:
        """Fuse an angle measurement (rad) with variance ``r`` (default ``r_angle``), taken at ``t_s``
        (default: now). Returns False if it was rejected (non-finite) or too old for the history."""
        z = float(angle_rad)
        r = self.r_angle if r is None else float(r)
        if not _isfinite(z) or not (r > 0 and _isfinite(r)):
            self.rejected += 1
            return False
        hist = self._hist
        if t_s is None or t_s >= self.t_s - 1e-9:
            self._update(z, r)
            hist[-1][8].append((z, r))
            self._store(hist[-1])
            return True
        # Find the last step at or before the measurement time.
        j = len(hist) - 1
        while j >= 0 and hist[j][0] > t_s + 1e-9:
            j -= 1
        if j < 0:
            self.dropped += 1
            return False
        entry = hist[j]
        self._x0, self._x1, self._p00, self._p01, self._p11 = entry[3:8]
        self._update(z, r)
        entry[8].append((z, r))
        self._store(entry)
        for m in range(j + 1, len(hist)):
            e = hist[m]
            self._predict(e[1], e[2])
            for zz, rr in e[8]:
                self._update(zz, rr)
            self._store(e)
            self.replayed_steps += 1
        return True

    def reset(self, angle_rad: float = 0.0, bias_rad_s: float = 0.0, initial_variance: tuple[float, float] = (1.0, 0.1)) -> None:
        self._x0, self._x1 = float(angle_rad), float(bias_rad_s)
        self._p00, self._p01, self._p11 = float(initial_variance[0]), 0.0, float(initial_variance[1])
        self._hist.clear()
        self._hist.append([self.t_s, 0.0, 0.0, self._x0, self._x1, self._p00, self._p01, self._p11, []])
