"""The traction-loss detector's classes and 29 features, the features computed causally one 20 Hz sample at a time (numpy only).

This is the one place the features are defined: the dataset builder
(:mod:`hil_sim.scenarios.traction`) runs every recorded run through :class:`TractionFeatures` exactly
as the device app (:mod:`edge.apps.traction_detector`) runs the live CAN samples through it, so
training and device cannot disagree.

Raw channels (:data:`RAW_CHANNELS`, the names of ``hil_sim/data/formula_student.mapping.json``): the
four wheel speeds (m/s, wheel circumferential speed), the IMU's specific force (m/s²) and angular
rates (rad/s), engine speed (rpm) and the steering-wheel angle (rad). The steering angle only enters
the yaw-gain denominator; like the seed's final model (seed 001 §4.1, "controls omitted") no driver
control (throttle, brake, steering, steering rate) is a feature itself.

Features (:data:`FEATURES`, in model order), seed 001 §2.4.1 unless marked *ours*:

- 0–10: the raw wheel speeds, ax, ay, az, roll/pitch/yaw rate, engine rpm;
- 11–15: first differences per sample ``Δx_t = x_t − x_{t−1}`` (0 on a run's first sample) of rpm and
  the four wheel speeds (units per sample, i.e. per 50 ms at 20 Hz);
- 16–19: front and rear axle mean wheel speed, left − right sum difference
  ``(v_FL + v_RL) − (v_FR + v_RR)``, population variance of the four wheel speeds (m²/s²);
- 20: vehicle speed estimate ``max(0, mean(v_FL, v_FR))`` smoothed by a 3-sample rolling median —
  causal here (the current and two previous samples; the seed's pandas median is not stated to be
  causal, a device can only use the past);
- 21: axle speed delta ratio ``(v_r − v_f) / v̂`` when ``v̂ > 0.1 m/s``, else 0;
- 22–23: yaw gain ``r / (δ·v̂)`` when ``v̂ > 1 m/s`` and ``|δ·v̂| > 1e−6``, else 0, and yaw status
  ``tanh(yaw gain)``; δ is the steering-wheel angle (rad) — the seed's steering input is in its
  simulator's units, which it does not give;
- 24–28 (*ours*, the seed's 29 include controls we omit): first differences of ax, ay and yaw rate,
  and the front-axle and rear-axle left − right wheel-speed differences ``v_FL − v_FR``, ``v_RL − v_RR``.

Example::

    feats = TractionFeatures()
    row = feats.update(raw_sample)          # (29,) float64, a view into a preallocated buffer
    table = features_of_run(raw_run)        # (T, 12) → (T, 29), the same code over a recorded run
"""

from __future__ import annotations

import math

import numpy as np

from edge.errors import EdgeValueError

WHEELS = ("fl", "fr", "rl", "rr")

#: Raw per-sample inputs, in order (mapping feature names).
RAW_CHANNELS = (
    "wheel_speed_fl_mps", "wheel_speed_fr_mps", "wheel_speed_rl_mps", "wheel_speed_rr_mps",
    "ax_mps2", "ay_mps2", "az_mps2",
    "roll_rate_rads", "pitch_rate_rads", "yaw_rate_rads",
    "engine_rpm", "steering_wheel_angle_rad",
)

#: The model's 29 features, in order.
FEATURES = (
    "wheel_speed_fl_mps", "wheel_speed_fr_mps", "wheel_speed_rl_mps", "wheel_speed_rr_mps",
    "ax_mps2", "ay_mps2", "az_mps2",
    "roll_rate_rads", "pitch_rate_rads", "yaw_rate_rads",
    "engine_rpm",
    "rpm_rate", "wheel_speed_rate_fl", "wheel_speed_rate_fr", "wheel_speed_rate_rl", "wheel_speed_rate_rr",
    "wheel_speed_front_avg_mps", "wheel_speed_rear_avg_mps", "wheel_speed_left_right_diff_mps",
    "wheel_speed_variance_m2ps2",
    "vehicle_speed_est_mps", "axle_speed_delta_ratio",
    "yaw_gain", "yaw_status",
    "ax_rate", "ay_rate", "yaw_rate_rate", "front_left_right_diff_mps", "rear_left_right_diff_mps",
)

#: Units of :data:`FEATURES` (rates are per sample).
FEATURE_UNITS = (
    "m/s", "m/s", "m/s", "m/s", "m/s^2", "m/s^2", "m/s^2", "rad/s", "rad/s", "rad/s", "rpm",
    "rpm/sample", "m/s/sample", "m/s/sample", "m/s/sample", "m/s/sample",
    "m/s", "m/s", "m/s", "m^2/s^2", "m/s", "", "1/m", "", "m/s^2/sample", "m/s^2/sample", "rad/s/sample",
    "m/s", "m/s",
)

#: The detector's classes, index = class id: no event first, then the five events of seed 001.
CLASSES = ("GRIP", "STANDSTILL", "LOCKUP", "POWEROVER", "LIFTOFF", "UNDERSTEER")
EVENT_CLASSES = CLASSES[1:]

N_RAW = len(RAW_CHANNELS)
N_FEATURES = len(FEATURES)
assert N_FEATURES == 29 and len(FEATURE_UNITS) == N_FEATURES

# raw indices
_FL, _FR, _RL, _RR, _AX, _AY, _AZ, _P, _Q, _R, _RPM, _STEER = range(N_RAW)
# indices of the raw channels differenced for features 11–15 and 24–26
_DIFF_SOURCES = np.array([_RPM, _FL, _FR, _RL, _RR, _AX, _AY, _R])
_DIFF_TARGETS = np.array([11, 12, 13, 14, 15, 24, 25, 26])

SPEED_EST_MIN_MPS = 0.1     # below it the axle ratio is 0 (seed 001)
YAW_GAIN_MIN_MPS = 1.0      # below it the yaw gain is 0 (seed 001)
YAW_GAIN_MIN_DENOM = 1e-6


class TractionFeatures:
    """Streaming feature engineering: feed one raw sample (:data:`RAW_CHANNELS` order), get 29 features.

    State: the previous raw sample (for the differences) and the last three front-axle speed
    estimates (for the rolling median). :meth:`reset` starts a new run (differences 0, median over
    what has arrived since), which the device app calls whenever its input stream breaks. No
    allocation per call: :meth:`update` writes into one preallocated row and returns it (copy it
    if you keep it).

    Example::

        feats = TractionFeatures()
        for raw in samples:
            row = feats.update(raw)
    """

    def __init__(self) -> None:
        self._row = np.zeros(N_FEATURES, np.float64)
        self._prev = np.zeros(N_RAW, np.float64)
        self._speed_hist = np.zeros(3, np.float64)
        self._speed_count = 0
        self._has_prev = False

    def reset(self) -> None:
        """Forget the past: the next sample is treated as a run's first."""
        self._has_prev = False
        self._speed_count = 0

    def update(self, raw: np.ndarray) -> np.ndarray:
        """One raw sample (12,) → the feature row (29,), float64. Raises EdgeValueError on a wrong
        shape; non-finite raw values give non-finite features (the caller checks and resets)."""
        x = np.asarray(raw, dtype=np.float64)
        if x.shape != (N_RAW,):
            raise EdgeValueError(f"expected one raw sample of {N_RAW} channels {RAW_CHANNELS}, got shape {x.shape}; "
                                 "pass the channels in RAW_CHANNELS order")
        row = self._row
        row[0:11] = x[0:11]
        if self._has_prev:
            row[_DIFF_TARGETS] = x[_DIFF_SOURCES] - self._prev[_DIFF_SOURCES]
        else:
            row[_DIFF_TARGETS] = 0.0
        self._prev[:] = x
        self._has_prev = True
        fl, fr, rl, rr = float(x[_FL]), float(x[_FR]), float(x[_RL]), float(x[_RR])
        front = 0.5 * (fl + fr)
        rear = 0.5 * (rl + rr)
        mean = 0.25 * (fl + fr + rl + rr)
        row[16] = front
        row[17] = rear
        row[18] = (fl + rl) - (fr + rr)
        row[19] = 0.25 * ((fl - mean) ** 2 + (fr - mean) ** 2 + (rl - mean) ** 2 + (rr - mean) ** 2)
        # causal 3-sample rolling median of max(0, front average)
        hist = self._speed_hist
        hist[0], hist[1] = hist[1], hist[2]
        hist[2] = max(0.0, front)
        self._speed_count = min(self._speed_count + 1, 3)
        speed = _median_tail(hist, self._speed_count)
        row[20] = speed
        row[21] = (rear - front) / speed if speed > SPEED_EST_MIN_MPS else 0.0
        denom = float(x[_STEER]) * speed
        if speed > YAW_GAIN_MIN_MPS and abs(denom) > YAW_GAIN_MIN_DENOM:
            gain = float(x[_R]) / denom
        else:
            gain = 0.0
        row[22] = gain
        row[23] = math.tanh(gain)
        row[27] = fl - fr
        row[28] = rl - rr
        return row


def _median_tail(hist: np.ndarray, count: int) -> float:
    """Median of the last ``count`` (1–3) entries of a 3-slot history, without allocating."""
    c = float(hist[2])
    if count == 1:
        return c
    b = float(hist[1])
    if count == 2:
        return 0.5 * (b + c)
    a = float(hist[0])
    return max(min(a, b), min(max(a, b), c))


def features_of_run(raw: np.ndarray) -> np.ndarray:
    """A recorded run's raw samples (T, 12) → features (T, 29), through :class:`TractionFeatures`
    (the device's code, sample by sample)."""
    raw = np.asarray(raw, dtype=np.float64)
    if raw.ndim != 2 or raw.shape[1] != N_RAW:
        raise EdgeValueError(f"expected raw samples shaped (T, {N_RAW}) in RAW_CHANNELS order, got {raw.shape}")
    feats = TractionFeatures()
    out = np.empty((len(raw), N_FEATURES), np.float64)
    for k in range(len(raw)):
        out[k] = feats.update(raw[k])
    return out
