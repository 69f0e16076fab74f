"""The hybrid estimator's confidence gates: how much of the network's correction the cascade adds.

:func:`edge.apps.hybrid_estimator.blend_residual` publishes ``physics + w · correction``; the app's
weight per quantity (sideslip, yaw rate) is the smaller of two gates', each causal, stdlib-only and
cheap at 100 Hz:

- :class:`ConsistencyGate` — the kinematic consistency of the estimate with the measured a_y
  (``a_y = v_x (β̇ + r)`` for any vehicle): a correction that makes the estimate less consistent than
  the physics alone is shrunk away;
- :class:`InnovationGate` — the physics' own fit: the single-track observer's normalised innovation
  squared, averaged; while it is small the linear nominal model explains this vehicle and the physics
  alone is published (issue 16 item 5: the hybrid must never be worse than its physics).
"""

from __future__ import annotations

import math

from edge.control.filters import WeightedAverage
from edge.errors import EdgeValueError

#: The confidence gate's constants (:class:`ConsistencyGate`). Chosen on validation vehicles only:
#: three fresh draws of ``TRAINING_FAMILY`` (seed 1616, never trained on, never ``HELD_OUT_VEHICLES``)
#: over the cross-vehicle manoeuvres, FP32 and INT8 (48 rows), grid-searched for the fewest rows where
#: the gated hybrid is above its physics (2 of 48, ungated 4), then the lowest mean RMSE / physics.
GATE_LEAK_TIME_S = 0.5        # the kinematic integral forgets with this time constant
GATE_ENERGY_TIME_S = 0.5      # the mean square of its residual is averaged over about this long
GATE_FLOOR_RAD = 0.002        # residuals below this (sensor noise) count as consistent
GATE_RATIO_FULL = 0.8         # w = 1 while the corrected residual is at most this × the physics'
GATE_RATIO_NONE = 2.0         # w = 0 from this ratio on (smoothstep between)


def _smoothstep(u: float) -> float:
    """0 at u ≤ 0, 1 at u ≥ 1, 3u² − 2u³ between (smooth at both ends)."""
    u = min(max(u, 0.0), 1.0)
    return u * u * (3.0 - 2.0 * u)


class ConsistencyGate:
    """The confidence in the network's corrections, from signals the device has.

    Kinematics gives ``a_y = v_x (β̇ + r)`` for any vehicle, so ``∫(a_y/v_x − r) dt − Δβ`` is zero for
    a consistent estimate (β, r). Each step this integral is kept, leaking with ``leak_time_s``, for
    the physics alone and for each quantity corrected on its own (the corrected sideslip with the
    physics' yaw rate, and the other way round); its mean square is averaged over ``energy_time_s``.
    A quantity's weight (in [0, 1], a smoothstep of ``ratio = rms(corrected) / rms(physics)``, both
    floored at ``floor_rad``) is 1 while ``ratio ≤ ratio_full`` and 0 from ``ratio_none`` on: a
    correction that makes the estimate less consistent with the measured a_y is shrunk away (with
    ``ratio_full`` < 1, one only as consistent as the physics keeps a weight just below 1: 0.93 at
    the defaults).

    :meth:`step` takes the physics (β_PM, r_PM) and the ungated corrected estimate (physics + the
    bounded correction) in rad and rad/s, a_y in m/s² and v_x in m/s; it returns (w_β, w_r). It is
    causal, numpy-free and deterministic; :meth:`reset` after any cycle without a network output.
    """

    def __init__(self, dt_s: float, leak_time_s: float = GATE_LEAK_TIME_S, energy_time_s: float = GATE_ENERGY_TIME_S,
                 floor_rad: float = GATE_FLOOR_RAD, ratio_full: float = GATE_RATIO_FULL,
                 ratio_none: float = GATE_RATIO_NONE):
        if not (dt_s > 0 and leak_time_s > 0 and energy_time_s > 0 and floor_rad > 0 and 0 < ratio_full < ratio_none):
            raise EdgeValueError(f"ConsistencyGate needs dt_s, leak_time_s, energy_time_s, floor_rad > 0 and "
                                 f"0 < ratio_full < ratio_none; got {dt_s}, {leak_time_s}, {energy_time_s}, "
                                 f"{floor_rad}, {ratio_full}, {ratio_none}")
        self.dt_s = float(dt_s)
        self._leak = math.exp(-dt_s / leak_time_s)
        self._avg = 1.0 - math.exp(-dt_s / energy_time_s)
        self._floor2 = float(floor_rad) ** 2
        self.ratio_full, self.ratio_none = float(ratio_full), float(ratio_none)
        self.reset()

    def reset(self) -> None:
        """Forget the history (the next step starts the integrals afresh)."""
        self._prev: tuple[float, float] | None = None
        self._int = [0.0, 0.0, 0.0]   # leaky integrals: physics, corrected β with physics r, physics β with corrected r
        self._energy = [0.0, 0.0, 0.0]

    def _weight(self, energy: float, energy_pm: float) -> float:
        ratio = math.sqrt((energy + self._floor2) / (energy_pm + self._floor2))
        return _smoothstep((self.ratio_none - ratio) / (self.ratio_none - self.ratio_full))

    def step(self, beta_pm: float, r_pm: float, beta_corr: float, r_corr: float, ay_mps2: float,
             vx_mps: float) -> tuple[float, float]:
        if self._prev is None:
            self._prev = (beta_pm, beta_corr)  # no history yet: both as consistent as the physics
            w = self._weight(0.0, 0.0)
            return w, w
        kin = ay_mps2 / max(vx_mps, 1.0) * self.dt_s      # a_y/v dt: the kinematic β̇ + r
        d_pm, d_corr = beta_pm - self._prev[0], beta_corr - self._prev[1]
        self._prev = (beta_pm, beta_corr)
        terms = (kin - r_pm * self.dt_s - d_pm, kin - r_pm * self.dt_s - d_corr, kin - r_corr * self.dt_s - d_pm)
        for k, term in enumerate(terms):
            self._int[k] = self._leak * self._int[k] + term
            self._energy[k] += self._avg * (self._int[k] * self._int[k] - self._energy[k])
        return self._weight(self._energy[1], self._energy[0]), self._weight(self._energy[2], self._energy[0])


#: The innovation gate's constants (:class:`InnovationGate`). Chosen on validation vehicles only by
#: ``python -m export.recipes.hybrid_innovation_gate models/hybrid_estimator.edgebundle``: three fresh
#: draws of ``TRAINING_FAMILY`` (seed 3116, which no training, test or other choice uses) over the
#: cross-vehicle manoeuvres with their own noise, FP32 and INT8 (48 rows), combined with the
#: consistency gate as the app combines them; grid-searched for the fewest rows where the gated hybrid
#: is above its physics (0 of 48; the consistency gate alone: 13), then the lowest mean RMSE / physics
#: (sideslip 0.80, yaw rate 0.91; the consistency gate alone 0.98 and 0.84).
INNOVATION_TIME_CONSTANT_S = 1.0
INNOVATION_SIDESLIP_NIS = (0.02, 0.12)   # (w = 0 at or below, w = 1 at or above) the averaged NIS
INNOVATION_YAW_RATE_NIS = (0.0, 0.3)


class InnovationGate:
    """The confidence in the network's corrections from the physics' own fit: the single-track
    observer's normalised innovation squared (:attr:`~edge.apps.hybrid_physics.VehiclePhysics.nis`),
    averaged causally with ``time_constant_s`` (an exponential average normalised by its weight, as
    :attr:`edge.apps.vehicle_baselines.SingleTrackKalman.nis_mean`). While it is small the linear
    nominal model explains this vehicle's a_y and a_y/v, and the physics alone is published; while it
    is large the network corrects. Per quantity (sideslip, yaw rate) the weight is a smoothstep of the
    averaged NIS from 0 at ``(low, high)[0]`` to 1 at ``[1]``.

    :meth:`update` every cycle the physics steps (a NaN NIS, the observer restarted, restarts the
    average); :meth:`weights` returns (w_β, w_r), both 0 before any update. Causal, stdlib only.
    """

    def __init__(self, dt_s: float, time_constant_s: float = INNOVATION_TIME_CONSTANT_S,
                 sideslip_nis: tuple[float, float] = INNOVATION_SIDESLIP_NIS,
                 yaw_rate_nis: tuple[float, float] = INNOVATION_YAW_RATE_NIS):
        ranges = (tuple(map(float, sideslip_nis)), tuple(map(float, yaw_rate_nis)))
        if not (dt_s > 0 and time_constant_s > 0 and all(len(r) == 2 and 0 <= r[0] < r[1] for r in ranges)):
            raise EdgeValueError(f"InnovationGate needs dt_s, time_constant_s > 0 and NIS ranges (low, high) with "
                                 f"0 <= low < high; got {dt_s}, {time_constant_s}, {sideslip_nis}, {yaw_rate_nis}")
        self._average = WeightedAverage(time_constant_s, dt_s)
        self.ranges = ranges

    def reset(self) -> None:
        """Forget the average (after the physics restarted)."""
        self._average.reset()

    def update(self, nis: float) -> None:
        if not math.isfinite(nis):
            self.reset()
            return
        self._average.update(nis)

    @property
    def nis_mean(self) -> float:
        """The averaged NIS (NaN before the first update)."""
        return self._average.value

    def weights(self) -> tuple[float, float]:
        """(w_β, w_r) for the current average."""
        return self.weights_at(self.nis_mean)

    def weights_at(self, nis_mean: float) -> tuple[float, float]:
        """(w_β, w_r) for an averaged NIS ``nis_mean`` (NaN: no average yet, the physics alone)."""
        if not math.isfinite(nis_mean):
            return 0.0, 0.0
        (lo_b, hi_b), (lo_r, hi_r) = self.ranges
        return _smoothstep((nis_mean - lo_b) / (hi_b - lo_b)), _smoothstep((nis_mean - lo_r) / (hi_r - lo_r))
