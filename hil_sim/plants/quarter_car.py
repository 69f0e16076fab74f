"""Quarter-car (front-left corner) for tyre-load truth, as the physical part of seed 003's estimator.

Two masses on a spring–damper suspension and a spring tyre (no tyre damping, as in seed 003), batched::

    m_s·z̈_s = −k_s·(z_s − z_u) − c_s·(ż_s − ż_u)
    m_u·z̈_u =  k_s·(z_s − z_u) + c_s·(ż_s − ż_u) + F_t
    F_t     = max(k_t·(z_r − z_u), −F_static)       tyre force change from static, up on the wheel
    F_z     = F_static + F_t ≥ 0                    tyre load; 0 when the wheel leaves the road

z measured from static equilibrium, up positive; z_r(t) is the road under the tyre. RK4 at ≤ 1 ms
(wheel hop ≈ 13 Hz, body ≈ 1.2 Hz). Outputs: body and wheel acceleration, suspension deflection and
velocity, the road height, and the truth tyre load (N).

Parameters (:class:`QuarterCarParams`) are assumptions for a mid-size car's front corner: sprung
400 kg, unsprung 40 kg, spring 25 kN/m, damper 2.0 kN·s/m, tyre 250 kN/m.

Not modelled (seed 003 saw the effect in its results): the rear wheel hitting the same bump later
through body pitch — a quarter car has no pitch; also tyre enveloping of short bumps, suspension
bump stops, and damper asymmetry.

Example::

    car = QuarterCar(batch=2)
    car.step(0.001, road_height_m=np.array([0.0, 0.02]))
    car.signals()["true_tyre_load_n"]
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from edge.errors import EdgeValueError

GRAVITY_MPS2 = 9.80665


@dataclasses.dataclass(frozen=True)
class QuarterCarParams:
    sprung_mass_kg: float = 400.0
    unsprung_mass_kg: float = 40.0
    spring_n_per_m: float = 25_000.0
    damper_n_s_per_m: float = 2_000.0
    tyre_n_per_m: float = 250_000.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            if not getattr(self, f.name) > 0:
                raise EdgeValueError(f"QuarterCarParams.{f.name} must be > 0, got {getattr(self, f.name)}")

    @property
    def static_load_n(self) -> float:
        return (self.sprung_mass_kg + self.unsprung_mass_kg) * GRAVITY_MPS2

    def natural_frequencies_hz(self) -> tuple[float, float]:
        """Undamped body and wheel-hop frequencies of the linear two-mass system."""
        ms, mu, ks, kt = self.sprung_mass_kg, self.unsprung_mass_kg, self.spring_n_per_m, self.tyre_n_per_m
        a = ms * mu
        b = -(ms * (ks + kt) + mu * ks)
        c = ks * kt
        roots = np.sort(np.roots([a, b, c]).real)
        return tuple(float(math.sqrt(r) / (2 * math.pi)) for r in roots)


class QuarterCar:
    """The corner, ``batch`` runs at once. State z_s, z_u (m), ż_s, ż_u (m/s) from static equilibrium."""

    def __init__(self, params: QuarterCarParams | None = None, batch: int = 1, max_step_s: float = 0.001):
        self.params = params if params is not None else QuarterCarParams()
        self.batch = int(batch)
        self.max_step_s = float(max_step_s)
        self.t_s = 0.0
        self._y = np.zeros((4, self.batch))
        self._road = np.zeros(self.batch)
        self._road_rate = np.zeros(self.batch)

    def _tyre_force(self, z_u: np.ndarray, road: np.ndarray) -> np.ndarray:
        """Tyre force change from static, upward on the wheel (N); the tyre lifts off at −F_static."""
        return np.maximum(self.params.tyre_n_per_m * (road - z_u), -self.params.static_load_n)

    def _derivative(self, y: np.ndarray, road: np.ndarray) -> np.ndarray:
        p = self.params
        z_s, z_u, v_s, v_u = y
        suspension = p.spring_n_per_m * (z_s - z_u) + p.damper_n_s_per_m * (v_s - v_u)
        tyre = self._tyre_force(z_u, road)
        return np.stack([v_s, v_u, -suspension / p.sprung_mass_kg, (suspension + tyre) / p.unsprung_mass_kg])

    def step(self, dt_s: float, road_height_m) -> None:
        """Advance ``dt_s`` with the road height under the tyre going linearly from the last value to
        ``road_height_m`` (m, per run)."""
        dt_total = float(dt_s)
        if not (math.isfinite(dt_total) and dt_total > 0):
            raise EdgeValueError(f"step needs a finite dt_s > 0, got {dt_s!r}")
        target = np.broadcast_to(np.asarray(road_height_m, dtype=float), (self.batch,))
        if not np.all(np.isfinite(target)):
            raise EdgeValueError(f"road height must be finite, got {road_height_m}")
        n = max(1, math.ceil(dt_total / self.max_step_s - 1e-9))
        h = dt_total / n
        start = self._road
        for i in range(n):
            r0 = start + (target - start) * (i / n)
            r1 = start + (target - start) * ((i + 1) / n)
            rm = 0.5 * (r0 + r1)
            y = self._y
            k1 = self._derivative(y, r0)
            k2 = self._derivative(y + 0.5 * h * k1, rm)
            k3 = self._derivative(y + 0.5 * h * k2, rm)
            k4 = self._derivative(y + h * k3, r1)
            self._y = y + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        self._road_rate = (target - start) / dt_total
        self._road = target.copy()
        self.t_s += dt_total

    def signals(self) -> dict[str, np.ndarray]:
        p = self.params
        z_s, z_u, v_s, v_u = self._y
        acc = self._derivative(self._y, self._road)
        return {
            "body_accel_mps2": acc[2],
            "wheel_accel_mps2": acc[3],
            "suspension_deflection_m": z_s - z_u,
            "suspension_velocity_mps": v_s - v_u,
            "road_height_m": self._road.copy(),
            "true_body_height_m": z_s.copy(),
            "true_wheel_height_m": z_u.copy(),
            "true_tyre_load_n": p.static_load_n + self._tyre_force(z_u, self._road),
        }
