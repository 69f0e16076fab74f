"""Speed-bump tracks for the quarter-car (seed 003): three bumps, varied speed and height.

Training grid of seed 003: speed 5–11 km/h in 2 km/h steps, bump height 0–8 cm in 2 cm steps, three
equal bumps; test track: 6 km/h over bumps of 1, 7 and 5 cm. The bump shape (a 0.5 m long
half-cosine) and the 8 m spacing are our assumptions. Output at 100 Hz (seed 003 logged every 0.01 s).

Example::

    data = run_bump_track(speeds_kmh=[6.0], heights_m=[(0.01, 0.07, 0.05)])
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from edge.errors import EdgeValueError
from hil_sim.plants.quarter_car import QuarterCar, QuarterCarParams

KMH = 1 / 3.6

#: Noise on the quarter car's measured signals (our assumptions: an automotive accelerometer on the
#: body, a ride-height sensor and its derivative, a road-preview height, wheel-speed-derived speed);
#: standard deviations in the signals' units. The tyre-load recipe trains with it, the HIL rig's ECU adds it.
DEFAULT_BUMP_NOISE: dict[str, float] = {"body_accel_mps2": 0.05, "suspension_deflection_m": 0.0005,
                                        "suspension_velocity_mps": 0.005, "road_height_m": 0.0005, "speed_mps": 0.03}


def bump_profile(x_m: np.ndarray, heights_m: Sequence[float], first_at_m: float = 5.0,
                 spacing_m: float = 8.0, length_m: float = 0.5) -> np.ndarray:
    """Road height (m) at positions ``x_m`` for bumps of ``heights_m`` (half-cosines ``length_m`` long)."""
    x = np.asarray(x_m, dtype=float)
    z = np.zeros_like(x)
    for i, height in enumerate(heights_m):
        start = first_at_m + i * spacing_m
        inside = (x >= start) & (x <= start + length_m)
        z = np.where(inside, height * 0.5 * (1 - np.cos(2 * np.pi * (x - start) / length_m)), z)
    return z


def seed_003_training_grid() -> tuple[list[float], list[tuple[float, float, float]]]:
    """Speeds × equal-bump heights of seed 003's training data (flattened, one run each)."""
    speeds, heights = [], []
    for v in (5.0, 7.0, 9.0, 11.0):
        for h in (0.0, 0.02, 0.04, 0.06, 0.08):
            speeds.append(v)
            heights.append((h, h, h))
    return speeds, heights


def run_bump_track(
    speeds_kmh: Sequence[float],
    heights_m: Sequence[Sequence[float]],
    rate_hz: float = 100.0,
    params: QuarterCarParams | None = None,
    track_length_m: float = 35.0,
) -> dict[str, np.ndarray]:
    """One run per (speed, bump heights) pair; rows run-major with ``run``, ``t_s``, ``x_m`` and the
    quarter-car signals. Runs last until the slowest reaches ``track_length_m``."""
    if len(speeds_kmh) != len(heights_m) or not speeds_kmh:
        raise EdgeValueError(f"need one bump set per speed, got {len(speeds_kmh)} speeds and {len(heights_m)} sets")
    speed = np.asarray(speeds_kmh, dtype=float) * KMH
    if np.any(speed <= 0):
        raise EdgeValueError(f"speeds must be > 0 km/h, got {speeds_kmh}")
    runs = speed.size
    car = QuarterCar(params, batch=runs)
    dt = 1.0 / rate_hz
    steps = int(np.ceil(track_length_m / speed.min() / dt)) + 1
    records: dict[str, list[np.ndarray]] = {}
    for k in range(steps):
        x = speed * k * dt
        road = np.array([bump_profile(x[i:i + 1], heights_m[i])[0] for i in range(runs)])
        if k > 0:
            car.step(dt, road)
        for name, value in {"x_m": x, **car.signals()}.items():
            records.setdefault(name, []).append(value)
    out = {"run": np.repeat(np.arange(runs), steps), "t_s": np.tile(np.arange(steps) * dt, runs)}
    for name, values in records.items():
        out[name] = np.stack(values, axis=1).reshape(-1)
    out["cond_speed_kmh"] = np.repeat(np.asarray(speeds_kmh, dtype=float), steps)
    out["cond_max_bump_m"] = np.repeat([max(h) for h in heights_m], steps)
    return out
