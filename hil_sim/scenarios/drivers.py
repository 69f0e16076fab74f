"""Driver models: what turns a manoeuvre description into steering, throttle and brake over time.

A :class:`Driver` pairs a lateral part (open-loop steering-wheel profile, path follower, circle
follower) with a longitudinal part (speed hold, scripted pedals, or speed hold then scripted pedals
from an event time). All parts work on a batch of runs at once: every callable takes the time in s
and returns arrays of shape (B,) (or scalars, broadcast).

Path following is pure pursuit from the rear axle with a look-ahead of ``lookahead_s``·v_x (at least
``min_lookahead_m``); the speed hold is a PI controller on v_x with anti-windup, braking when too fast.

Example::

    driver = Driver(PathFollower(lambda x: 3.5 * (x > 50)), SpeedHold(lambda t: 20.0))
    steer, throttle, brake = driver.commands(t_s, model, dt_s)
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

TimeFn = Callable[[float], "np.ndarray | float"]


class OpenLoopSteer:
    """Steering-wheel angle from a profile ``steering_wheel_rad(t_s)``."""

    def __init__(self, steering_wheel_rad: TimeFn):
        self.steering_wheel_rad = steering_wheel_rad

    def steer(self, t_s: float, model) -> np.ndarray:
        return np.broadcast_to(np.asarray(self.steering_wheel_rad(t_s), dtype=float), (model.batch,)) / model.params.steering_ratio


class _PurePursuit:
    def __init__(self, lookahead_s: float = 0.9, min_lookahead_m: float = 6.0):
        self.lookahead_s = lookahead_s
        self.min_lookahead_m = min_lookahead_m

    def _lookahead(self, model) -> np.ndarray:
        return np.maximum(self.min_lookahead_m, self.lookahead_s * np.abs(model.vx))

    def _rear_axle(self, model) -> tuple[np.ndarray, np.ndarray]:
        b = model.params.cg_to_rear_m
        return model.X - b * np.cos(model.yaw), model.Y - b * np.sin(model.yaw)

    def _steer_to(self, model, xr, yr, xt, yt) -> np.ndarray:
        cos_y, sin_y = np.cos(model.yaw), np.sin(model.yaw)
        dx = (xt - xr) * cos_y + (yt - yr) * sin_y
        dy = -(xt - xr) * sin_y + (yt - yr) * cos_y
        return np.arctan(2.0 * model.params.wheelbase_m * dy / np.maximum(dx * dx + dy * dy, 1e-6))


class PathFollower(_PurePursuit):
    """Follow the world path y = ``path_y(x)`` (vectorised over x), driving towards +x."""

    def __init__(self, path_y: Callable[[np.ndarray], np.ndarray], lookahead_s: float = 0.9, min_lookahead_m: float = 6.0):
        super().__init__(lookahead_s, min_lookahead_m)
        self.path_y = path_y

    def steer(self, t_s: float, model) -> np.ndarray:
        xr, yr = self._rear_axle(model)
        xt = xr + self._lookahead(model)
        return self._steer_to(model, xr, yr, xt, np.asarray(self.path_y(xt), dtype=float))


class CircleFollower(_PurePursuit):
    """Follow a circle of ``radius_m`` that starts at the origin heading +x, to the left for direction +1."""

    def __init__(self, radius_m, direction=1.0, lookahead_s: float = 0.6, min_lookahead_m: float = 4.0):
        super().__init__(lookahead_s, min_lookahead_m)
        self.radius_m = np.asarray(radius_m, dtype=float)
        self.direction = np.sign(np.asarray(direction, dtype=float))

    def steer(self, t_s: float, model) -> np.ndarray:
        xr, yr = self._rear_axle(model)
        r, d = self.radius_m, self.direction
        cy = d * r
        angle = np.arctan2(yr - cy, xr)
        target = angle + d * self._lookahead(model) / r
        return self._steer_to(model, xr, yr, r * np.cos(target), cy + r * np.sin(target))


class SpeedHold:
    """PI speed control on v_x towards ``target_mps(t_s)``; throttle and brake in 0..1."""

    def __init__(self, target_mps: TimeFn, kp: float = 0.25, ki: float = 0.08, brake_gain: float = 0.08):
        self.target_mps = target_mps
        self.kp, self.ki, self.brake_gain = kp, ki, brake_gain
        self._integral: np.ndarray | None = None

    def reset(self) -> None:
        self._integral = None

    def pedals(self, t_s: float, model, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        if self._integral is None:
            self._integral = np.zeros(model.batch)
        error = np.broadcast_to(np.asarray(self.target_mps(t_s), dtype=float), (model.batch,)) - model.vx
        demand = self.kp * error + self.ki * self._integral
        throttle = np.clip(demand, 0.0, 1.0)
        # integrate only while not saturated (anti-windup) and not braking
        active = (demand > 0.0) & (demand < 1.0) | ((demand >= 1.0) & (error < 0)) | ((demand <= 0.0) & (error > 0))
        self._integral = np.where(active, self._integral + error * dt_s, self._integral)
        brake = np.clip(-self.brake_gain * (error + 0.5), 0.0, 1.0) * (demand <= 0.0)
        return throttle, brake


class ScriptedPedals:
    """Throttle and brake straight from profiles of time."""

    def __init__(self, throttle: TimeFn = lambda t: 0.0, brake: TimeFn = lambda t: 0.0):
        self.throttle, self.brake = throttle, brake

    def reset(self) -> None:
        pass

    def pedals(self, t_s: float, model, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        shape = (model.batch,)
        return (np.broadcast_to(np.asarray(self.throttle(t_s), dtype=float), shape),
                np.broadcast_to(np.asarray(self.brake(t_s), dtype=float), shape))


class SpeedThenPedals:
    """Hold a speed until ``event_s``, then scripted pedals (the seeds' traction-loss triggers); with
    ``after`` None the pedals stay where the speed hold last put them (the driver holds the throttle)."""

    def __init__(self, target_mps: TimeFn, event_s: float, after: ScriptedPedals | None = None):
        self.hold = SpeedHold(target_mps)
        self.event_s = event_s
        self.after = after
        self._frozen: tuple[np.ndarray, np.ndarray] | None = None

    def reset(self) -> None:
        self.hold.reset()
        self._frozen = None

    def pedals(self, t_s: float, model, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        if t_s < self.event_s:
            self._frozen = self.hold.pedals(t_s, model, dt_s)
            return self._frozen
        if self.after is None:
            if self._frozen is None:
                self._frozen = (np.zeros(model.batch), np.zeros(model.batch))
            return self._frozen
        return self.after.pedals(t_s, model, dt_s)


class Driver:
    """Lateral and longitudinal parts together: ``commands(t_s, model, dt_s) -> (steer_road_rad, throttle, brake)``."""

    def __init__(self, lateral, longitudinal):
        self.lateral, self.longitudinal = lateral, longitudinal

    def reset(self) -> None:
        self.longitudinal.reset()

    def commands(self, t_s: float, model, dt_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        steer = self.lateral.steer(t_s, model)
        throttle, brake = self.longitudinal.pedals(t_s, model, dt_s)
        return steer, throttle, brake


def smooth_step(t: float, t0: float, duration: float) -> float:
    """0 before ``t0``, 1 after ``t0 + duration``, a cosine ramp between."""
    if t <= t0:
        return 0.0
    if t >= t0 + duration:
        return 1.0
    return 0.5 * (1.0 - math.cos(math.pi * (t - t0) / duration))
