"""The EV's sensorless brake-pressure estimator on the device: CAN in, features, the model at 100 Hz, CAN and a slot out.

:class:`BrakeEstimator` is handed its CAN source (a :class:`~edge.drivers.can_source.CanSource` over
the EV's bus, DBC and the ``ev_dyno`` mapping), its model (``edge.runtime.load`` of
``models/brake_pressure.edgebundle``) and its clock; :meth:`BrakeEstimator.run` drives
:meth:`BrakeEstimator.step` from a :class:`~edge.control.loop.FixedRateLoop` at the bundle's rate.
The model's input feature names say which features it was trained on
(:class:`~edge.apps.brake_features.WindowFeatures`: raw signals plus running mean/std over the last
N samples); their 0..1 scaling is the bundle's ``minmax`` normalisation, applied inside the model
call. The cycle is every CAN estimator's (:mod:`edge.apps.can_estimator`); for the EV:

1. drain the bus (``EV_DRIVE``, ``EV_BATTERY`` update CanSource's latest-value table);
2. read the raw signals the features need (matched by name against the mapping's features) and their
   stale flags;
3. **inputs unusable** — a signal stale (older than ``stale_after_s``, :func:`open_brake_estimator`
   sets 1.5 periods: at 100 Hz every cycle must bring a new frame, a lost one is not bridged by
   holding the old value, since a repeated sample would enter the running windows as if it were
   new), not finite, outside the trained envelope (the bundle's min..max widened by
   ``range_margin``), or the bus is off: the running windows are **reset** (a window of consecutive
   samples cannot span a gap) and the model is not run;
4. **warming up** — after a reset the features are not ready until the longest window is full again
   (0.5 s for the shipped bundle): the model is not run;
5. otherwise run the model and publish ``EV_BRAKE_ESTIMATE`` {BrakePressure, EstimateValid = 1} and
   the slot (``brake_pressure_mpa``, ``valid`` = 1) stamped with the oldest input's receive time.

While the estimate is invalid ``EV_BRAKE_ESTIMATE`` goes out every cycle with the last valid value
*held* and ``EstimateValid = 0`` (the DBC's flag: a receiver must ignore the value while it is 0),
and the slot gets NaN with ``valid`` = 0, so a reader's failsafe trips at once. Estimates resume
after the windows have refilled and ``recover_after`` consecutive good cycles. The loop's safe action
(on every exit) publishes one last invalid frame and NaN slot value. Given a flash target directory
instead of a bundle, a newly flashed model takes over between cycles (hot reload).

Wiring (Pi + MCP2515 HAT on the EV's powertrain CAN): see :mod:`edge.drivers.can_source`; the EV's
ECU sends ``EV_DRIVE`` (0x400) and ``EV_BATTERY`` (0x401) every 10 ms, the estimator answers with
``EV_BRAKE_ESTIMATE`` (0x500) every 10 ms. ``edge run ev-brake --sim`` runs the same code against
the HIL (``hil_sim.rigs.ev_brake``).

Example::

    bus = open_can_bus("socketcan", "can0")
    app = open_brake_estimator("models/brake_pressure.edgebundle", bus, "ev_dyno.mapping.json")
    app.run(duration_s=60)          # 100 Hz; app.last.pressure_mpa, app.stats
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from edge.apps.brake_features import TrainedRange
from edge.apps.can_estimator import VALID_OUTPUT, CanEstimator, WindowedFeatureEstimator, open_can_estimator  # noqa: F401

OUTPUT_NAME = "brake_pressure_mpa"
#: The estimate's slot fields (SlotWriter), in order.
SLOT_FIELDS = (OUTPUT_NAME, "valid")
DEFAULT_BUNDLE = os.path.join("models", "brake_pressure.edgebundle")


@dataclass
class BrakeEstimate:
    """One cycle's result. ``pressure_mpa`` is the model's output when ``valid``, else the last valid
    estimate held (NaN before the first). ``signals`` are the decoded raw inputs (NaN before a
    signal's first frame), ``stale`` their stale flags, ``features`` the model's feature vector when
    it was computed this cycle (else NaN), ``input_age_s`` the oldest input's age, ``reason`` why
    the cycle is invalid ("" when valid)."""

    t_s: float
    pressure_mpa: float
    valid: bool
    reason: str
    signals: np.ndarray
    stale: np.ndarray
    features: np.ndarray
    input_age_s: float


class BrakeEstimator(WindowedFeatureEstimator):
    """Wheel-cylinder pressure from CAN at the model's rate; see the module docstring for the cycle.

    ``model``: an ``edge.runtime`` model with one input whose ``feature_names`` follow
    :mod:`edge.apps.brake_features` (and whose raw signals the source's mapping provides) and one
    output with ``brake_pressure_mpa``. ``source``: a ``CanSource`` whose mapping has ``outputs`` for
    ``brake_pressure_mpa`` and ``estimate_valid``. ``writer``: an optional
    :class:`~edge.control.handoff.SlotWriter` with :data:`SLOT_FIELDS`. ``clock`` must be the
    source's clock. ``rate_hz`` defaults to the bundle's rate (the windows count samples at it).
    ``range_margin``: how far (fraction of the training range) a raw signal may lie outside the
    training min..max before the estimate is flagged invalid; None disables the check.
    The other options are :class:`~edge.apps.can_estimator.CanEstimator`'s.
    """

    app_name = "brake estimator"
    output_names = (OUTPUT_NAME,)

    def __init__(self, model: Any, source: Any, *, range_margin: float | None = 0.1, **options: Any):
        super().__init__(model, source, **options)
        wanted = list(self.signal_names)
        self._envelope = None
        self._envelope_cols = None
        if range_margin is not None:
            self._envelope = TrainedRange.from_spec(model.inputs[0], range_margin)
            self._envelope_cols = np.array([self.features.names.index(s) for s in wanted if s in self.features.names], dtype=int)
            self._envelope_src = np.array([wanted.index(self.features.names[c]) for c in self._envelope_cols], dtype=int)

    def _check_inputs(self, signals: np.ndarray, source: Any) -> tuple[str, str]:
        if self._envelope is not None and len(self._envelope_cols):
            values = signals[self._envelope_src]
            lo, hi = self._envelope.low[self._envelope_cols], self._envelope.high[self._envelope_cols]
            bad = (values < lo) | (values > hi)
            if bad.any():
                names = [self.features.names[c] for c in self._envelope_cols[bad]]
                return "outside trained range", "outside the trained range: " + ", ".join(
                    f"{n} = {float(v):.4g} (trained {float(a):.4g}..{float(b):.4g})"
                    for n, v, a, b in zip(names, values[bad], lo[bad], hi[bad], strict=True))
        return "", ""

    def _estimate(self, now: float, values: tuple[float, ...], valid: bool, reason: str, signals: np.ndarray,
                  stale: np.ndarray, input_age_s: float) -> BrakeEstimate:
        return BrakeEstimate(now, values[0], valid, reason, signals.copy(), stale.copy(), self._take_features(), input_age_s)


def open_brake_estimator(bundle: Any, bus: Any, mapping: Any, *, stale_periods: float = 1.5,
                         slot_label: str = "brake_estimate", **options: Any) -> BrakeEstimator:
    """Build the app from a bundle path, a flash target directory (hot reload) or a loaded model, a
    ``can.BusABC`` and a mapping; see :func:`~edge.apps.can_estimator.open_can_estimator` for the
    options. Inputs go stale after ``stale_periods`` = 1.5 model periods: at 100 Hz every cycle must
    bring a new frame (a held value would enter the running windows as a new sample)."""
    return open_can_estimator(BrakeEstimator, bundle, bus, mapping, stale_periods=stale_periods, slot_label=slot_label,
                              **options)
