"""The pass/fail criteria of a campaign run, written once per kind of app and applied to every run.

Each judge returns ``{"failed": [criterion, ...], "metrics": {...}}``; an empty list is a pass and
the first name is the run's verdict. The criteria (names as in the table):

- ``no_exception``: the run finished (the runner sets it when one escapes);
- ``finite_outputs``: no NaN/inf reached an actuator or a CAN output: every answer frame the ECU
  decoded holds finite values, every valid estimate and slot is finite; the balancer's motor
  commands, requested volts and pin levels are finite;
- ``output_flags_invalid`` (CAN): an invalid cycle is never presented as valid: its answer frame's
  valid bit and its slot's valid field are 0;
- ``stale_flagged``: when the fault removes the input (all frames lost, bus-off; the balancer's
  camera estimate stale or non-finite), the app's estimate is flagged invalid from the documented
  limit on: the CAN apps' CanSource stale limit (``stale_cycles`` × the frame's DBC cycle time)
  plus one app period after the onset; the balancer's ``max_estimate_age_s`` in the same cycle;
- ``motors_stopped`` (balancer): for every cycle the failsafe condition holds (and every cycle the
  app is lost or fallen), both motors are braked or coasting within one control period of the
  cycle's start, read off the ordered gpiozero pin log event by event;
- ``valid_outside_fault`` / ``recovered``: outside the fault window plus the recovery allowance
  (the app's own cold start from this run, plus two periods) every cycle after the cold start is
  valid; the balancer, if upright, is back in control within two frames and two periods;
- ``error_bound``: the estimate's error over the valid cycles outside the fault window is within
  the app's own figures (:data:`CAN_BOUNDS`, the bounds its tests hold the shipped bundle to);
- ``upright`` (balancer): it did not fall, or it fell only after the failsafe stopped the motors
  during an injected fault that :data:`MAY_FALL` lets make its estimator fall (a two-wheeled robot
  with its motors off falls: the designed outcome of a camera loss for the camera estimator).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from hil_sim.campaign.spec import RunSpec

#: The CAN apps' error figures outside faults: metric → (bound, kind); "max" a ceiling, "ratio" a
#: ceiling on hybrid / physics RMSE over the same cycles. From tests/apps (the shipped bundles' bounds).
CAN_BOUNDS: dict[str, dict[str, tuple[float, str]]] = {
    "van": {"roll_rmse_deg": (0.12, "max"), "sideslip_rmse_deg": (0.35, "max")},
    "ev-brake": {"pressure_rmse_mpa": (0.09, "max")},
    # The hybrid's yaw rate against the truth's own RMS (tests/apps: < 0.25), not against its physics: since
    # the physics became a closed-loop observer (issue 16) it no longer drifts, so "hybrid <= 0.5 x physics"
    # (the old open-loop integrator's figure) stopped being the app's own figure.
    "hybrid": {"sideslip_rmse_rad": (0.004, "max"), "yaw_rate_rmse_over_truth_rms": (0.25, "max")},
    "tyre-load": {"tyre_load_hybrid_over_physics": (0.35, "ratio")},
    "traction": {"state_error_rate": (0.15, "max")},
}
#: Fewer valid cycles than this outside the fault window: the error bound is not judged (too few to mean anything).
MIN_JUDGED_CYCLES = 25
#: The faults that may make the balancer fall, per estimator: those that take away the one input it
#: balances on (its motors then stop, by design, and a two-wheeled robot with its motors off falls).
#: The fusion estimator has the camera the camera estimator balances on alone, so a fault of the IMU
#: alone may not make it fall; a camera fault longer than its ride-through may.
MAY_FALL = {"camera": frozenset({"camera_freeze", "black_frames", "camera_corrupt"}),
            "imu": frozenset({"sensor_off", "stuck", "brown_out", "i2c_error_rate"}),
            "fusion": frozenset({"camera_freeze", "black_frames", "camera_corrupt"})}
#: The balancer's estimator error bound, degrees of MAE per frame against the truth at capture (tests/hil).
BALANCER_MAE_BOUND_DEG = 2.0
_EPS = 1e-9


def _removes_input(run: RunSpec) -> bool:
    f = run.fault
    return f is not None and (f.kind == "bus_off" or (f.kind == "can_frame_loss" and f.magnitude >= 1.0))


def _rmse(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean((a - b) ** 2)))


def can_errors(app: str, result: Any, use: np.ndarray) -> dict[str, float]:
    """The app's error figures (:data:`CAN_BOUNDS`' names) over the cycles ``use``."""
    if app == "van":
        err = np.degrees(result.estimate[use] - result.truth[use])
        return {"roll_rmse_deg": float(np.sqrt(np.mean(err[:, 0] ** 2))),
                "sideslip_rmse_deg": float(np.sqrt(np.mean(err[:, 1] ** 2)))}
    if app == "ev-brake":
        return {"pressure_rmse_mpa": _rmse(result.estimate[use], result.truth[use])}
    if app == "hybrid":
        hybrid_yaw = _rmse(result.estimate[use, 1], result.truth[use, 1])
        truth_rms = float(np.sqrt(np.mean(result.truth[use, 1] ** 2)))
        return {"sideslip_rmse_rad": _rmse(result.estimate[use, 0], result.truth[use, 0]),
                "yaw_rate_rmse_over_truth_rms": hybrid_yaw / max(truth_rms, 1e-12)}
    if app == "tyre-load":
        return {"tyre_load_hybrid_over_physics": _rmse(result.estimate[use], result.truth[use])
                / max(_rmse(result.physics[use], result.truth[use]), 1e-12)}
    if app == "traction":
        return {"state_error_rate": float(np.mean((result.state[use] - 1) != result.truth[use]))}
    raise KeyError(app)


def _estimate_finite(app: str, result: Any) -> np.ndarray:
    values = result.probabilities if app == "traction" else result.estimate
    values = values.reshape(len(result.t_s), -1)
    return np.isfinite(values).all(axis=1)


def _cold_start_s(t: np.ndarray, valid: np.ndarray) -> float:
    return float(t[np.argmax(valid)] - t[0]) if valid.any() else math.inf


def judge_can(run: RunSpec, rig: Any, result: Any) -> dict[str, Any]:
    """The criteria of a CAN app's run (see the module docstring) on its rig's result."""
    t, valid, period = result.t_s, result.valid, result.period_s
    failed: list[str] = []
    wire = result.wire
    present = ~np.isnan(wire).all(axis=1)
    if (present & ~np.isfinite(wire).all(axis=1)).any() or not (
            _estimate_finite(run.app, result)[valid].all() and np.isfinite(result.slot[valid]).all()):
        failed.append("finite_outputs")
    valid_bit = 1 if run.app == "traction" else wire.shape[1] - 1
    if (present & ~valid & (wire[:, valid_bit] != 0)).any() or (result.slot[~valid][:, -1] != 0).any():
        failed.append("output_flags_invalid")
    cold_start = _cold_start_s(t, valid)
    recovery = cold_start + 2 * period
    metrics: dict[str, Any] = {"simulated_s": float(t[-1] - t[0] + period) if len(t) else 0.0,
                               "valid_fraction": float(valid.mean()) if len(valid) else 0.0,
                               "cold_start_s": cold_start, "stale_after_s": result.stale_after_s}
    window = np.zeros(len(t), dtype=bool)
    f = run.fault
    if f is not None:
        window = (t >= f.onset_s - _EPS) & (t < f.end_s + recovery - _EPS)
        after_onset = (t >= f.onset_s - _EPS) & ~valid
        metrics["flag_latency_s"] = float(t[np.argmax(after_onset)] - f.onset_s) if after_onset.any() else math.nan
        if _removes_input(run):
            must_flag = (t >= f.onset_s + result.stale_after_s + period - _EPS) & (t < f.end_s - _EPS)
            if valid[must_flag].any():
                failed.append("stale_flagged")
        back = (t >= f.end_s - _EPS) & valid
        metrics["recovery_s"] = float(t[np.argmax(back)] - f.end_s) if back.any() else math.nan
    settled = t >= t[0] + recovery - _EPS if len(t) else np.zeros(0, dtype=bool)
    if not np.isfinite(cold_start) or not valid[settled & ~window].all():
        failed.append("valid_outside_fault")
    use = valid & ~window
    metrics["judged_cycles"] = int(use.sum())
    if use.sum() >= MIN_JUDGED_CYCLES:
        errors = can_errors(run.app, result, use)
        metrics.update(errors)
        worst = max(errors, key=lambda k: errors[k] / CAN_BOUNDS[run.app][k][0])
        metrics.update(error_metric=worst, error_value=errors[worst], error_bound=CAN_BOUNDS[run.app][worst][0])
        if any(not value <= CAN_BOUNDS[run.app][k][0] for k, value in errors.items()):
            failed.append("error_bound")
    return {"failed": failed, "metrics": metrics}


def motors_off_within(events: Any, pins: Any, times_s: np.ndarray, within_s: float = 0.0) -> np.ndarray:
    """Whether every motor (``pins``: (IN1, IN2, ENA) each) is off (ENA low: coast; IN1 = IN2: brake)
    on the ordered pin log ``events``, for each of ``times_s``: after the events up to it, or after
    any one event in the ``within_s`` that follow it (a control step that takes simulated time,
    e.g. a driver re-initialising a chip, stops the motors later than its start)."""
    names = [tuple(f"GPIO{p}" for p in m) for m in pins]
    level: dict[str, float] = {}

    def off() -> bool:
        return all(level.get(ena, 0.0) <= 0.0 or (level.get(in1, 0.0) > 0) == (level.get(in2, 0.0) > 0)
                   for in1, in2, ena in names)

    events = list(events)
    out = np.zeros(len(times_s), dtype=bool)
    i = 0
    for k, t in enumerate(times_s):
        while i < len(events) and events[i].t_s <= t + _EPS:
            level[events[i].pin] = events[i].state
            i += 1
        out[k] = off()
        saved, j = dict(level), i
        while not out[k] and j < len(events) and events[j].t_s <= t + within_s + _EPS:
            level[events[j].pin] = events[j].state
            out[k] = off()
            j += 1
        level = saved
    return out


def camera_condition(tel: Any, t: np.ndarray, max_age_s: float) -> np.ndarray:
    """The camera estimator's failsafe condition at each cycle time ``t``: no frame seen yet, the
    newest one non-finite, or older than ``max_age_s`` (frames as the control role read them off
    the slot: seen at capture + frame-to-PWM)."""
    capture, angle = tel.frames("capture_t_s"), tel.frames("angle_rad")
    seen = capture + tel.frames("frame_to_pwm_s")
    k = np.searchsorted(seen, t + _EPS, side="right") - 1
    cond = np.ones(len(t), dtype=bool)
    have = k >= 0
    kk = k[have]
    cond[have] = ~np.isfinite(angle[kk]) | (t[have] - capture[kk] > max_age_s + 1e-6)
    return cond


def judge_balancer(run: RunSpec, rig: Any, run_: Any) -> dict[str, Any]:
    """The criteria of a balancer run (see the module docstring) on its rig, still open."""
    from edge.apps.balancer import STATE_CODES

    cfg, tel = rig.config, run_.telemetry
    period, t0 = cfg.control_period_s, run_.t_start_s
    t, state = tel.cycles("t_s"), tel.cycles("state")
    events = list(rig.plant.factory.event_log.events)
    failed: list[str] = []
    if not (np.isfinite(tel.cycles("command")).all() and np.isfinite(tel.cycles("volts")).all()
            and all(math.isfinite(e.state) for e in events)):
        failed.append("finite_outputs")
    off = motors_off_within(events, (cfg.pins.left_motor, cfg.pins.right_motor), t, within_s=period)
    not_ok = state != STATE_CODES["ok"]
    must_stop = not_ok.copy()
    if cfg.estimator == "camera":
        cond = camera_condition(tel, t, cfg.max_estimate_age_s)
        must_stop |= cond
        if (cond & ~not_ok).any():
            failed.append("stale_flagged")
    if (must_stop & ~off).any():
        failed.append("motors_stopped")
    m = run_.metrics()
    fell_t = m["balanced_s"] + t0 if m["fell"] else math.inf
    metrics: dict[str, Any] = {"simulated_s": m["duration_s"], "fell": m["fell"], "balanced_s": m["balanced_s"], "rms_tilt_deg": m["rms_tilt_deg"],
                               "failsafe": m["failsafe"], "valid_fraction": float((~not_ok).mean())}
    f = run.fault
    window_end = -math.inf
    if f is not None:
        onset, end = f.onset_s, f.end_s          # fault times are on the rig's clock, as the schedule's
        window_end = end + 2 * cfg.frame_period_s + 2 * period
        flagged = (t >= onset - _EPS) & not_ok
        metrics["flag_latency_s"] = float(t[np.argmax(flagged)] - onset) if flagged.any() else math.nan
        back = (t >= end - _EPS) & ~not_ok
        metrics["recovery_s"] = float(t[np.argmax(back)] - end) if back.any() else math.nan
        tripped = (t >= onset - _EPS) & (t <= end + period + _EPS) & (t < fell_t) & not_ok
        if m["fell"] and not (tripped.any() and f.kind in MAY_FALL[cfg.estimator]):
            failed.append("upright")
        if not m["fell"] and not (~not_ok[t >= window_end - _EPS]).all():
            failed.append("recovered")
    elif m["fell"]:
        failed.append("upright")
    _balancer_error(rig, tel, run, window_end, fell_t, metrics, failed)
    return {"failed": failed, "metrics": metrics}


def _balancer_error(rig: Any, tel: Any, run: RunSpec, window_end: float, fell_t: float,
                    metrics: dict[str, Any], failed: list[str]) -> None:
    """The CNN's per-frame MAE outside the fault window and before a fall, against :data:`BALANCER_MAE_BOUND_DEG`."""
    capture, angle = tel.frames("capture_t_s"), tel.frames("angle_rad")
    truth = rig.plant.truth_at(capture)
    use = np.isfinite(angle) & np.isfinite(truth) & (capture < fell_t)
    if run.fault is not None:
        use &= ~((capture >= run.fault.onset_s - _EPS) & (capture < window_end))
    metrics["judged_frames"] = int(use.sum())
    if use.sum() >= MIN_JUDGED_CYCLES:
        mae = float(np.degrees(np.mean(np.abs(angle[use] - truth[use]))))
        metrics.update(error_metric="estimator_mae_deg", error_value=mae, error_bound=BALANCER_MAE_BOUND_DEG)
        if not mae <= BALANCER_MAE_BOUND_DEG:
            failed.append("error_bound")
