"""The control role: slot + encoders → estimator → failsafe and fall latch → cascade → both wheels.

:class:`BalanceController` is the cascade (speed → lean setpoint → angle → volts → L298N command);
:class:`ControlRole` is the 100 Hz step a :class:`~edge.control.loop.FixedRateLoop` calls, with the
failsafe (:class:`~edge.control.failsafe.Failsafe`: stale, non-finite or no estimate → motors off in
that cycle) and the fall latch (tilt beyond the limit, or blind for longer than ``max_blind_s`` →
motors off until :meth:`ControlRole.rearm`).
"""

from __future__ import annotations

import logging
import math
import time
from typing import Any

from edge.apps.balancer.config import BalancerConfig
from edge.apps.balancer.devices import BalancerDevices
from edge.apps.balancer.estimators import make_estimator
from edge.apps.balancer.telemetry import STATE_CODES, Telemetry
from edge.clock import Clock, MonotonicClock
from edge.control import PID, CascadePID, Failsafe, LowPassFilter
from edge.errors import EdgeValueError

__all__ = ["BalanceController", "ControlRole"]

_perf = time.perf_counter
log = logging.getLogger("edge.apps.balancer")


class BalanceController:
    """The cascade: ground speed → lean-angle setpoint → angle loop → terminal voltage → L298N command.

    Built on :class:`~edge.control.pid.CascadePID` (outer: speed, inner: angle; gains from
    :class:`BalanceGains`). :meth:`command` maps volts onto the L298N's signed command: the driver's
    deadband supplies the break-away voltage, so a command ``c`` gives ``V_ba + |c|·(span − V_ba)`` at
    the terminals and a requested ``V`` becomes ``c = (|V| − 0)/(span − V_ba)``: the motor sees
    ``V + sign(V)·V_ba`` (seed 004: adding the break-away voltage worked better than more gain).
    """

    def __init__(self, config: BalancerConfig):
        g = config.gains
        self.config = config
        limit = config.span_v
        speed = PID(g.speed_kp_rad_per_mps, g.speed_ki_rad_per_m, 0.0,
                    output_limits=(-g.max_lean_setpoint_rad, g.max_lean_setpoint_rad), name="speed")
        # Reverse-acting: leaning forward (θ > θ_sp) needs a forward (positive) voltage.
        angle = PID(-g.angle_kp_v_per_rad, -g.angle_ki_v_per_rad_s, -g.angle_kd_v_s_per_rad,
                    output_limits=(-limit, limit), derivative_cutoff_hz=g.derivative_cutoff_hz, name="angle")
        self.cascade = CascadePID(speed, angle)
        self.volts = 0.0

    def update(self, speed_mps: float, angle_rad: float, dt_s: float) -> float:
        """One step; returns the requested terminal voltage (V, before break-away compensation)."""
        self.volts = self.cascade.update(0.0, speed_mps, angle_rad, dt_s)
        return self.volts

    @property
    def lean_setpoint_rad(self) -> float:
        return self.cascade.inner_setpoint

    def command(self, volts: float) -> float:
        """The L298N command in [-1, 1] for a requested voltage (0 inside the zero band)."""
        c = self.config
        if abs(volts) < c.zero_band_v:
            return 0.0
        return max(-1.0, min(1.0, volts / (c.span_v - c.breakaway_v)))

    def reset(self) -> None:
        self.cascade.reset()
        self.volts = 0.0


class ControlRole:
    """The control process's step (call it from a 100 Hz :class:`~edge.control.loop.FixedRateLoop`).

    ``reader`` is the inference slot's :class:`~edge.control.handoff.SlotReader` (None for the ``imu``
    estimator); ``devices`` a :class:`BalancerDevices`. ``state`` is ``waiting`` (no estimate yet),
    ``ok``, ``lost`` (failsafe: motors off until fresh data) or ``fallen`` (tilt beyond the limit:
    motors off until :meth:`rearm`). ``stop_motors`` is the safe action (brake or coast per config).
    ``estimator`` is the :class:`~edge.apps.balancer.estimators.Estimator` ``config.estimator`` names.
    """

    def __init__(self, reader: Any, devices: BalancerDevices, config: BalancerConfig, *, clock: Clock | None = None,
                 telemetry: Telemetry | None = None):
        if reader is None and config.estimator != "imu":
            raise EdgeValueError(f"the {config.estimator!r} estimator needs the inference slot's reader")
        if devices.imu is None and config.estimator != "camera":
            raise EdgeValueError(f"the {config.estimator!r} estimator needs an MPU-6050 (devices.imu)")
        self.reader = reader
        self.devices = devices
        self.config = config
        self.clock = clock if clock is not None else MonotonicClock()
        self.telemetry = telemetry if telemetry is not None else Telemetry()
        self.controller = BalanceController(config)
        self.estimator = make_estimator(config, devices.imu)
        self.failsafe = Failsafe(self.estimator.max_age_s, self.stop_motors, on_recover=self._on_recover,
                                 name=f"{config.estimator} estimate")
        self._speed_filter = LowPassFilter(cutoff_hz=config.gains.speed_cutoff_hz,
                                           sample_rate_hz=1.0 / config.control_period_s)
        self.fallen = False
        self.fall_count = 0
        self.fallen_at_s = math.nan
        self.fall_reason = ""
        self._lost_since = math.nan
        self.angle_rad = math.nan
        self.rate_rads = 0.0
        self.speed_mps = 0.0
        self.command = 0.0
        self.volts = 0.0                 # this cycle's requested terminal voltage (V)
        self.age_s = math.inf            # this cycle's estimate age as the failsafe judged it (s)
        self.last_camera_seq = 0

    # -- safety ------------------------------------------------------------------------------------
    def stop_motors(self) -> None:
        """The safe action: brake or coast both wheels (``config.safe_stop``). Never raises past a
        failing side: the other side is still stopped."""
        motors = self.devices.motors
        if motors is None:
            return
        self.command = 0.0
        if self.config.safe_stop == "brake":
            try:
                motors.brake()
                return
            except Exception:
                pass
        motors.coast()

    def _on_recover(self) -> None:
        self.controller.reset()
        self._speed_filter.reset()
        self.estimator.reset()
        self.rate_rads = 0.0

    def _latch_fall(self, now: float, reason: str) -> None:
        self.fallen = True
        self.fall_count += 1
        self.fallen_at_s = now
        self.fall_reason = reason
        log.warning("balancer: fall latched (%s); motors off until rearm()", reason)
        self.stop_motors()

    def _watch_for_a_fall(self, usable: bool, now: float) -> None:
        """Latch a fall: a usable lean beyond the tilt limit, or no usable estimate for ``max_blind_s``."""
        if self.fallen:
            return
        cfg = self.config
        if usable:
            self._lost_since = math.nan
            if abs(self.angle_rad) > cfg.tilt_limit_rad:
                self._latch_fall(now, f"tilt {math.degrees(self.angle_rad):+.1f}° beyond "
                                      f"±{math.degrees(cfg.tilt_limit_rad):.0f}°")
        elif self.failsafe.state == "lost":
            if not math.isfinite(self._lost_since):
                self._lost_since = now
            elif now - self._lost_since > cfg.max_blind_s:
                self._latch_fall(now, f"no usable estimate for {now - self._lost_since:.2f} s (> {cfg.max_blind_s} s)")

    def rearm(self) -> None:
        """The explicit reset after a fall: control resumes with fresh PIDs once the estimate is good
        and within the tilt limit."""
        self.fallen = False
        self._lost_since = math.nan
        self._on_recover()

    @property
    def state(self) -> str:
        return "fallen" if self.fallen else self.failsafe.state

    # -- the step ----------------------------------------------------------------------------------
    def step(self, tick: Any) -> None:
        """One control cycle. ``tick`` is the loop's :class:`~edge.control.loop.Tick` (``dt_s`` used)."""
        c0 = _perf()
        cfg = self.config
        dt = tick.dt_s if tick.dt_s > 0 else cfg.control_period_s
        now = self.clock.now()
        sample, new_frame = self._read_slot()
        wheel_rads = 0.5 * (self.devices.left_encoder.speed_rads() + self.devices.right_encoder.speed_rads())
        c1 = _perf()

        age, values = self.estimator.measure(sample, new_frame, now, dt)
        # The limit follows the estimator's mode (fusion degraded to the camera alone: the camera's limit).
        usable = self.failsafe.check_values(age, values, max_age_s=self.estimator.max_age_s)  # lost: stopped
        if usable:
            self.angle_rad, self.rate_rads = self.estimator.accept()
        self._watch_for_a_fall(usable, now)
        volts = 0.0
        if usable and not self.fallen:
            speed = cfg.wheel_radius_m * (wheel_rads + self.rate_rads)
            self.speed_mps = self._speed_filter.update(speed)
            volts = self.controller.update(self.speed_mps, self.angle_rad, dt)
            self.command = self.controller.command(volts)
        c2 = _perf()
        if usable and not self.fallen:
            self.devices.motors.drive(self.command, self.command)
        elif self.fallen:
            self.stop_motors()
        c3 = _perf()
        self._record(now, volts, age, sample if new_frame else None, c1 - c0, c2 - c1, c3 - c2)

    def _read_slot(self) -> tuple[Any, bool]:
        """The slot's newest sample (None without a slot) and whether it holds a frame not seen before."""
        sample = self.reader.read() if self.reader is not None else None
        if sample is None or sample.seq == 0:
            return sample, False
        seq = int(sample["frame_seq"])
        if seq == self.last_camera_seq:
            return sample, False
        self.last_camera_seq = seq
        return sample, True

    def _record(self, now: float, volts: float, age: float, new_sample: Any,
                read_cpu_s: float, control_cpu_s: float, pwm_cpu_s: float) -> None:
        """This cycle's telemetry row, and a frame row when ``new_sample`` (the slot's new frame) is given."""
        self.volts, self.age_s = volts, age
        tel = self.telemetry
        tel.add_cycle(t_s=now, angle_rad=self.angle_rad, rate_rads=self.rate_rads, speed_mps=self.speed_mps,
                      lean_setpoint_rad=self.controller.lean_setpoint_rad, volts=volts, command=self.command,
                      state=STATE_CODES[self.state], age_s=age, read_cpu_s=read_cpu_s, control_cpu_s=control_cpu_s,
                      pwm_cpu_s=pwm_cpu_s)
        if new_sample is None:
            return
        capture_s, published_s = new_sample.stamp_s, new_sample["published_s"]
        tel.add_frame(seq=new_sample["frame_seq"], capture_t_s=capture_s, angle_rad=new_sample["angle_rad"],
                      capture_wait_s=new_sample["capture_wait_s"], preprocess_s=new_sample["preprocess_s"],
                      inference_s=new_sample["inference_s"], handoff_s=now - published_s, read_cpu_s=read_cpu_s,
                      control_cpu_s=control_cpu_s, pwm_cpu_s=pwm_cpu_s, frame_to_slot_s=published_s - capture_s,
                      frame_to_pwm_s=self.clock.now() - capture_s)
