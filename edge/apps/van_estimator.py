"""The van's roll + sideslip estimator on the device: CAN in, the model at 50 Hz, CAN and a slot out.

:class:`VanEstimator` is handed its CAN source (a :class:`~edge.drivers.can_source.CanSource` over the
van's bus, DBC and mapping), its model (``edge.runtime.load`` of ``models/roll_sideslip.edgebundle``)
and its clock; :meth:`VanEstimator.run` drives :meth:`VanEstimator.step` from a
:class:`~edge.control.loop.FixedRateLoop` at the bundle's rate. The cycle is every CAN estimator's
(:mod:`edge.apps.can_estimator`); for the van:

1. drain the bus (the ``VAN_IMU`` and ``VAN_CHASSIS`` frames update CanSource's latest-value table);
2. read the six signals the model needs (matched by name: the bundle's input feature names are the
   mapping's feature names, or their running statistics, see below) with their stale flags;
3. **valid inputs** — every signal received within ``stale_after_s`` (CanSource's per-signal limit;
   :func:`open_van_estimator` sets 2.5 model periods: one lost frame is bridged by the value held,
   a second is not), finite, and the speed inside ``speed_range_mps`` (the envelope the model was
   trained on; sideslip means nothing at walking pace): push them into the running windows, and once
   the windows are full run the model, publish ``VAN_ESTIMATE``
   {RollAngle, SideslipAngle, EstimateValid = 1}, write the slot (``roll_rad``, ``sideslip_rad``,
   ``valid`` = 1) stamped with the oldest input's receive time, so a reader ages the measurement;
4. **otherwise the model is not run** (it never sees a stale or NaN input): ``VAN_ESTIMATE`` goes out
   with the last valid estimate *held* and ``EstimateValid = 0`` (the DBC's own flag: a receiver must
   ignore the values while it is 0), and the slot gets NaN values with ``valid`` = 0, so a
   :class:`~edge.control.failsafe.Failsafe` on the reader trips in the same cycle instead of waiting
   for the age limit. Estimates resume after ``recover_after`` consecutive good cycles.

**Running windows.** The shipped model sees the six signals and their mean and std over the last
10 and 25 samples (0.2 s and 0.5 s) for the lateral acceleration, roll rate, yaw rate and steering
angle: the bundle's feature names say so (:mod:`edge.apps.brake_features` layout), and
:class:`~edge.apps.can_estimator.WindowedFeatureEstimator` computes them sample by sample as the
recipe did. A gap in the inputs (stale, NaN, bus-off, speed outside the envelope) resets the windows;
estimates resume once 25 good samples are in (0.5 s), so no window spans the gap. A bundle of the six
raw signals alone (no windows) runs from its first sample.

**Baselines and residuals** (bundle 3.x, issue 16). A bundle whose ``training.baselines`` records the
nominal vehicle's constants gets, beside the six signals, the baselines of
:mod:`edge.apps.vehicle_baselines` as inputs (``roll_gradient_rad``, ``kinematic_sideslip_rad``,
``kf_sideslip_rad``: the app steps them every good cycle and restarts them after a gap, as the recipe
did per run), and its outputs ``roll_residual_rad`` / ``sideslip_residual_rad`` are corrections the app
adds to the roll-gradient and Kalman-filter baselines before publishing ``roll_rad`` / ``sideslip_rad``.
A bundle without them (2.x) runs as before.

**Sideslip fallback** (issue 16, item 3; any bundle whose ``training.baselines`` records the nominal
constants: 2.1.0 and 3.x). The learnt sideslip loses to the single-track Kalman filter wherever the
linear nominal model is the vehicle (low lateral slip, the nominal van), and beats it where the tyres
saturate or the vehicle is another. The app cannot see the manoeuvre; it sees the filter's
innovations: while their averaged NIS (:attr:`~edge.apps.vehicle_baselines.SingleTrackKalman.nis_mean`)
is under :data:`~edge.apps.vehicle_baselines.KF_HOLDS_BELOW_NIS`, a valid cycle publishes the filter's
sideslip instead of the network's (:class:`~edge.apps.vehicle_baselines.SideslipFallback`) and says so:
``sideslip_source`` (0 network, 1 baseline) in the estimate record and the slot, ``SideslipSource``
on ``VAN_ESTIMATE`` when the mapping has the ``sideslip_source`` output, and
``stats.sideslip_from_baseline`` counts those cycles. ``EstimateValid`` stays 1: the estimate is valid,
its source named. ``sideslip_fallback=False`` (``edge run van --no-sideslip-fallback``) turns it off.

**Training envelope.** A bundle with an input envelope (:mod:`edge.runtime.envelope`) has every window
checked before the model runs: outside it, the cycle is invalid ("out of envelope", ``EstimateValid``
= 0, counted in ``stats.out_of_envelope``), and ``VAN_ESTIMATE`` carries the baselines' values (roll
gradient, Kalman filter) instead of the held estimate — the fallback, for a receiver that accepts a
degraded value; the slot gets NaN as on every invalid cycle.

The loop's safe action (it runs on every exit: stop, signal, exception) publishes one last invalid
frame and NaN slot value, so nothing downstream keeps using an estimate from a dead estimator.

**Hot reload.** Given a flash target directory (``edge flash --target DIR``) instead of a bundle, the
app watches ``DIR/current`` with a :class:`~edge.deploy.reload.ModelReloader`: a newly flashed model
is verified, loaded, interface-checked, warmed up and probe-tested on a background thread and takes
over at the start of a cycle; one that fails any check is refused and the running model stays
(:func:`~edge.apps.can_estimator.open_can_estimator`).

Wiring (Pi + MCP2515 HAT on the van's chassis CAN): see :mod:`edge.drivers.can_source`; the van's
ECU sends ``VAN_IMU`` (0x120) and ``VAN_CHASSIS`` (0x121) every 20 ms, the estimator answers with
``VAN_ESTIMATE`` (0x320) every 20 ms. ``edge run van --sim`` runs the same code against the HIL
(``hil_sim.rigs.van``).

Example::

    bus = open_can_bus("socketcan", "can0")
    app = open_van_estimator("models/roll_sideslip.edgebundle", bus, "van.mapping.json")
    app.run(duration_s=60)          # 50 Hz; app.last.roll_rad, app.stats
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from edge.apps.can_estimator import (  # noqa: F401  (EstimatorStats, VALID_OUTPUT, CanEstimator: part of this module's API)
    VALID_OUTPUT,
    CanEstimator,
    EstimatorStats,
    WindowedFeatureEstimator,
    open_can_estimator,
)
from edge.apps.vehicle_baselines import (
    BASELINE_SIGNALS,
    KF_HOLDS_BELOW_NIS,
    SOURCE_SIGNALS,
    BaselineSignals,
    SideslipFallback,
)
from edge.errors import EdgeValueError

#: The mapping's output names this app publishes.
OUTPUT_NAMES = ("roll_rad", "sideslip_rad")
#: Where the published sideslip came from (the slot's field and the optional CAN mapping output):
#: ``SideslipFallback.NETWORK`` (0) or ``SideslipFallback.BASELINE`` (1, the Kalman filter).
SOURCE_FIELD = "sideslip_source"
#: The estimate's slot fields (SlotWriter), in order.
SLOT_FIELDS = (*OUTPUT_NAMES, SOURCE_FIELD, "valid")


#: Outside the envelope, the baselines CAN carries (flagged invalid) for (roll, sideslip) of a model
#: that is no residual: indices into BASELINE_SIGNALS (the roll gradient, the Kalman filter).
ENVELOPE_FALLBACK = (BASELINE_SIGNALS.index("roll_gradient_rad"), BASELINE_SIGNALS.index("kf_sideslip_rad"))


@dataclass
class VanEstimatorStats(EstimatorStats):
    """:class:`~edge.apps.can_estimator.EstimatorStats` plus ``sideslip_from_baseline``: the valid
    cycles whose published sideslip is the Kalman filter's (the fallback)."""

    sideslip_from_baseline: int = 0
DEFAULT_BUNDLE = os.path.join("models", "roll_sideslip.edgebundle")


@dataclass
class Estimate:
    """One cycle's result. ``roll_rad``/``sideslip_rad`` are the model's output when ``valid``, else
    the last valid estimate held (NaN before the first). ``features`` are the decoded signals in the
    app's ``signal_names`` order (NaN before a signal's first frame), ``stale`` their stale flags,
    ``input_age_s`` the oldest input's age, ``reason`` why the cycle is invalid ("" when valid),
    ``model_input`` this cycle's feature row in the bundle's order (signals and window statistics;
    NaN when the model had none), ``sideslip_source`` where ``sideslip_rad`` came from (0 the network,
    1 the Kalman filter: the fallback)."""

    t_s: float
    roll_rad: float
    sideslip_rad: float
    valid: bool
    reason: str
    features: np.ndarray
    stale: np.ndarray
    input_age_s: float
    model_input: np.ndarray | None = None
    sideslip_source: int = SideslipFallback.NETWORK


class VanEstimator(WindowedFeatureEstimator):
    """Roll + sideslip from CAN at the model's rate; see the module docstring for the cycle.

    ``model``: an ``edge.runtime`` model with one input whose ``feature_names`` the source's mapping
    provides and one output with ``roll_rad`` and ``sideslip_rad``. ``source``: a ``CanSource`` whose
    mapping has ``outputs`` for ``roll_rad``, ``sideslip_rad`` and ``estimate_valid``. ``writer``: an
    optional :class:`~edge.control.handoff.SlotWriter` with :data:`SLOT_FIELDS` (the app does not own
    it unless ``own_writer``). ``clock`` must be the source's clock. ``rate_hz`` defaults to the
    bundle's rate. ``speed_range_mps``: the envelope of valid estimates, on the ``vx_mps`` feature.
    ``reloader``: a :class:`~edge.deploy.reload.ModelReloader` whose model is ``model``; each cycle
    starts with its ``update()`` (never blocks), so a newly flashed model takes over between cycles.
    ``sideslip_fallback``: publish the Kalman filter's sideslip where its NIS is under
    ``fallback_nis_threshold`` (module docstring); None: on when the bundle records the baselines.
    The other options are :class:`~edge.apps.can_estimator.CanEstimator`'s.
    """

    app_name = "van estimator"
    output_names = OUTPUT_NAMES
    extra_slot_fields = (SOURCE_FIELD,)

    def __init__(self, model: Any, source: Any, *, speed_range_mps: tuple[float, float] = (5.0, 35.0),
                 speed_feature: str = "vx_mps", sideslip_fallback: bool | None = None,
                 fallback_nis_threshold: float = KF_HOLDS_BELOW_NIS, **options: Any):
        self.baselines = baselines_of(model)
        if sideslip_fallback and self.baselines is None:
            raise EdgeValueError("sideslip_fallback=True needs a bundle whose training.baselines records the nominal "
                                 "vehicle's constants (2.1.0 or later); this one has none: pass None or False")
        self._fallback_wanted = sideslip_fallback is not False
        self._fallback_rule = SideslipFallback(fallback_nis_threshold)
        self._source_now = self._held_source = SideslipFallback.NETWORK
        super().__init__(model, source, **options)
        self.stats = VanEstimatorStats()
        self._publish_source = SOURCE_FIELD in source.mapping.outputs
        lo, hi = speed_range_mps
        if not lo < hi:
            raise EdgeValueError(f"speed_range_mps must be (low, high) with low < high, got {speed_range_mps}")
        self.speed_range_mps = (float(lo), float(hi))
        wanted = list(self.signal_names)
        if speed_feature not in wanted:
            raise EdgeValueError(f"speed feature {speed_feature!r} is not a model input ({wanted})")
        self._speed_index = wanted.index(speed_feature)
        self.feature_names = self.signal_names  # the decoded signals (the model's row adds their windows)
        self._bind_baselines()

    # ---- the baselines (edge.apps.vehicle_baselines): model inputs and what residual outputs add to ----
    def _derived_signals(self, model: Any) -> tuple[str, ...]:
        return BASELINE_SIGNALS if self.baselines is not None and BASELINE_SIGNALS[0] in self.features.signals else ()

    def _bind_baselines(self) -> None:
        """Where the six signals the baselines need are, and which baseline each output adds to."""
        self._full = np.empty(len(self.features.signals), dtype=np.float64)
        derived = self._derived_signals(self.model)
        if tuple(self.features.signals) != (*self.signal_names, *derived):
            raise EdgeValueError(f"the model's signals {list(self.features.signals)} must be the CAN signals then the "
                                 f"baselines {list(derived)}; re-export the bundle")
        self._baseline_src = [self.signal_names.index(n) for n in SOURCE_SIGNALS] if self.baselines is not None else []
        self._base_now = (0.0, 0.0, 0.0)
        self.fallback = self._fallback_rule if self._fallback_wanted and self.baselines is not None else None

    def _bind_outputs(self, model: Any) -> None:
        names = list(model.outputs[0].feature_names or ())
        residual_of = (baselines_record(model) or {}).get("residual_of")
        if not residual_of:
            self._adds = None
            return super()._bind_outputs(model)
        wanted = [f"{n[:-4]}_residual_rad" for n in self.output_names]  # roll_rad -> roll_residual_rad
        if [n for n in wanted if n not in names] or baselines_of(model) is None:
            raise EdgeValueError(f"the model's outputs {names} must include {wanted} (residuals) and its manifest "
                                 "the baselines they correct")
        self._out_index = [names.index(n) for n in wanted]
        self._adds = [BASELINE_SIGNALS.index(residual_of[n]) for n in self.output_names]

    def _with_derived(self, signals: np.ndarray) -> np.ndarray:
        if self.baselines is None:
            return signals
        ay, r, steer, vx = (float(signals[i]) for i in self._baseline_src)
        self._base_now = self.baselines.step(ay, r, steer, vx)
        full = self._full
        n = len(signals)
        full[:n] = signals
        full[n:] = self._base_now[:len(full) - n]
        return full

    def _infer(self, x: Any) -> tuple[float, ...]:
        values = super()._infer(x)
        if self._adds is not None:
            values = tuple(v + self._base_now[i] for v, i in zip(values, self._adds, strict=True))
        if self.fallback is None:
            return values
        sideslip, self._source_now = self.fallback.choose(values[1], self._base_now[2], self.baselines.kf.nis_mean)
        return values[0], sideslip

    # ---- the sideslip's source: counted, in the slot and (if the mapping has it) on CAN -----------------
    def _on_valid_cycle(self, values: tuple[float, ...], resumed: bool) -> tuple[float, ...]:
        self._held_source = self._source_now
        if self._source_now == SideslipFallback.BASELINE:
            self.stats.sideslip_from_baseline += 1
        return values

    def _slot_extras(self) -> tuple[float, ...]:
        return (float(self._source_now),) if self._valid else self._nan_extras

    def _can_message(self, values: tuple[float, ...], valid: bool) -> dict[str, float]:
        message = super()._can_message(values, valid)
        if self._publish_source:  # the source of the sideslip this frame carries (held, or the baselines')
            fallback = not valid and getattr(self, "_fallback", False)
            held = SideslipFallback.BASELINE if fallback else self._held_source
            message[SOURCE_FIELD] = float(self._source_now if valid else held)
        return message

    def _on_gap(self) -> None:
        super()._on_gap()
        if self.baselines is not None:
            self.baselines.reset()  # as each recorded run started from a fresh state

    def _on_model_swap(self) -> None:
        self.baselines = baselines_of(self.model)
        self._bind_baselines()

    # ---- out of the envelope: the baselines' values, flagged invalid ----------------------------------
    def _invalid(self, now: float, kind: str, reason: str, *rest: Any) -> Estimate:
        self._fallback = kind == "out of envelope" and self.baselines is not None
        if self._fallback:
            reason += "; CAN carries the baselines' values (roll gradient, Kalman filter), EstimateValid 0"
        return super()._invalid(now, kind, reason, *rest)

    def _invalid_outputs(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        if getattr(self, "_fallback", False):
            # the baseline each output is (or, for a residual model, corrects): roll gradient, Kalman filter
            adds = self._adds if self._adds is not None else ENVELOPE_FALLBACK
            return tuple(self._base_now[i] for i in adds), self._nan_outputs
        return super()._invalid_outputs()

    def publish_invalid(self) -> None:
        self._fallback = False  # the loop's safe action: the last valid estimate, flagged invalid
        super().publish_invalid()

    def _model_input(self, signals: np.ndarray) -> tuple[str, str, Any]:
        self._source_now = SideslipFallback.NETWORK  # until this cycle's fallback decides otherwise
        return super()._model_input(signals)

    def _check_inputs(self, signals: np.ndarray, source: Any) -> tuple[str, str]:
        speed = float(signals[self._speed_index])
        lo, hi = self.speed_range_mps  # the trained envelope: sideslip means nothing at walking pace
        if not lo <= speed <= hi:
            return "speed out of range", f"speed {speed:.2f} m/s outside the trained range {lo:g}..{hi:g} m/s"
        return "", ""

    def _estimate(self, now: float, values: tuple[float, ...], valid: bool, reason: str, signals: np.ndarray,
                  stale: np.ndarray, input_age_s: float) -> Estimate:
        return Estimate(now, values[0], values[1], valid, reason, signals.copy(), stale.copy(), input_age_s,
                        self._take_features(), self._source_now if valid else self._held_source)


def baselines_record(model: Any) -> dict[str, Any] | None:
    """The bundle's ``training.baselines`` record (None for a bundle without, e.g. version 2)."""
    manifest = getattr(model, "manifest", None)
    record = (manifest.raw.get("training") or {}).get("baselines") if manifest is not None else None
    return record if isinstance(record, dict) else None


def baselines_of(model: Any) -> BaselineSignals | None:
    """The baselines the bundle was trained with (nominal constants, rate), or None."""
    record = baselines_record(model)
    return BaselineSignals.from_record(record) if record is not None else None


def open_van_estimator(bundle: Any, bus: Any, mapping: Any, *, slot_label: str = "van_estimate", **options: Any) -> VanEstimator:
    """Build the app from a bundle path, a flash target directory (hot reload) or a loaded model, a
    ``can.BusABC`` and a mapping; see :func:`~edge.apps.can_estimator.open_can_estimator` for the
    options (``db``, ``clock``, ``backend``, ``slot_name``, ``with_slot``, ``stale_periods`` = 2.5
    model periods: one lost frame is bridged, a second is not, ``reload_options``) and
    :class:`VanEstimator` for the app's own."""
    return open_can_estimator(VanEstimator, bundle, bus, mapping, slot_label=slot_label, **options)
