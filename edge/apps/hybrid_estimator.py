"""The cascaded hybrid estimator (seed 003) on the device: CAN in, physical models + LSTM at 100 Hz.

:class:`HybridEstimator` is handed its CAN source (a :class:`~edge.drivers.can_source.CanSource` over
the van's bus with ``hil_sim/data/hybrid.mapping.json``'s features), its model (``edge.runtime.load``
of ``models/hybrid_estimator.edgebundle``) and its clock; :meth:`HybridEstimator.run` drives
:meth:`HybridEstimator.step` from a :class:`~edge.control.loop.FixedRateLoop` at the bundle's rate
(100 Hz). Each cycle:

1. drain the bus (``HYBRID_IMU`` and ``HYBRID_CHASSIS`` update CanSource's latest-value table) and
   read the sensor features with their stale flags;
2. **valid inputs** (every one received within ``stale_after_s``, 2.5 periods by default, and
   finite; the bus not off): step the physical models of :mod:`edge.apps.hybrid_physics`
   (a single-track Kalman observer corrected by the measured a_y: sideslip β_PM, yaw rate r_PM)
   with this cycle's δ, v_x, a_y, append the row [physics outputs, sensors] (in the bundle's feature
   order) to the model's window; when the window is full and v_x is inside ``speed_range_mps`` (the
   trained envelope), run the LSTM, which outputs *corrections* to the physics (trained on truth −
   physics), and publish physics + w · correction (:func:`blend_residual`: each correction bounded to
   1.5 × the largest one trained on, ``training.physics.residual_limits``; w per quantity the
   smaller of two gates' (:mod:`edge.apps.hybrid_gates`): :class:`ConsistencyGate`, the kinematic
   consistency with the measured a_y, and :class:`InnovationGate`, the observer's normalised
   innovation squared averaged over about 1 s (updated on every cycle the physics steps): while it
   is small the linear nominal model explains this vehicle and the **physics alone** is published,
   so the network corrects only where the physics is seen to miss) on ``HYBRID_ESTIMATE``
   {SideslipAngle, YawRate, EstimateValid = 1} and the slot (``sideslip_rad``, ``yaw_rate_rads``,
   ``sideslip_pm_rad``, ``yaw_rate_pm_rads``, ``valid`` = 1). A window outside the bundle's
   training envelope (:mod:`edge.runtime.envelope`: Mahalanobis distance or a feature out of its
   range) is not given to the network: ``HYBRID_ESTIMATE`` carries the **physics alone** with
   ``EstimateValid = 0``, the slot NaN estimates, the physics fields and ``valid`` = 0, and
   ``stats.out_of_envelope`` counts it — the cascade falls back to its baseline, never to a guess;
3. **otherwise the model is not run**: ``HYBRID_ESTIMATE`` carries the last valid estimate *held*
   with ``EstimateValid = 0``, the slot NaN estimates with ``valid`` = 0 (the physics values are
   kept in the slot while the models still run, e.g. while the window fills). After a stale or
   non-finite input the physical models are *re-initialised* on the first good cycle — the
   single-track model in its steady state for the current δ and v, the yaw integrator at a_y/v (a
   steady turn), so no integrator carries the outage's gap — and the window refills, so estimates
   resume ``window`` cycles (0.2 s) after the inputs do. No window ever mixes rows from before and
   after an outage.

The cascade (physics step, window, LSTM, speed envelope, re-initialisation after a gap) is
:class:`CascadedEstimator`, written once; :class:`HybridEstimator` is its vehicle instance and
:class:`edge.apps.tyre_load_estimator.TyreLoadEstimator` its tyre-load instance (the quarter car).

The loop's safe action (on every exit) publishes one last invalid frame and NaN slot values. The
cycle is every CAN estimator's (:mod:`edge.apps.can_estimator`); given a flash target directory
instead of a bundle, a newly flashed model takes over between cycles (hot reload; when its manifest
carries other vehicle constants the physical models restart with them and the window refills).

Wiring: as :mod:`edge.apps.van_estimator` (Pi + MCP2515 HAT on the chassis CAN); the ECU sends
``HYBRID_IMU`` (0x130) and ``HYBRID_CHASSIS`` (0x131) every 10 ms, the estimator answers with
``HYBRID_ESTIMATE`` (0x330). ``edge run hybrid --sim`` runs this code against the HIL
(``hil_sim.rigs.hybrid``).

Example::

    bus = open_can_bus("socketcan", "can0")
    app = open_hybrid_estimator("models/hybrid_estimator.edgebundle", bus, "hybrid.mapping.json")
    app.run(duration_s=60)          # 100 Hz; app.last.yaw_rate_rads, app.stats
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from edge.apps.can_estimator import VALID_OUTPUT, CanEstimator, open_can_estimator  # noqa: F401
from edge.apps.hybrid_gates import ConsistencyGate, InnovationGate  # noqa: F401  (re-exported: the app's gates)
from edge.apps.hybrid_physics import VehicleConstants, VehiclePhysics
from edge.errors import EdgeValueError

#: The estimate's slot fields (SlotWriter), in order.
SLOT_FIELDS = ("sideslip_rad", "yaw_rate_rads", "sideslip_pm_rad", "yaw_rate_pm_rads", "valid")
#: The model's outputs (and the mapping's output names) this app publishes.
OUTPUT_NAMES = ("sideslip_rad", "yaw_rate_rads")
#: The model's outputs: the corrections it adds to the physical models' estimates (same order).
RESIDUAL_NAMES = ("sideslip_residual_rad", "yaw_rate_residual_rads")
#: Model input features computed on the device by the physical models, not read from CAN.
PHYSICS_FEATURES = ("sideslip_pm_rad", "yaw_rate_pm_rads")
#: The sensor features the physical models step on.
STEER, SPEED, LATERAL = "road_wheel_angle_rad", "vx_mps", "ay_mps2"
DEFAULT_BUNDLE = os.path.join("models", "hybrid_estimator.edgebundle")


@dataclass
class CascadeCycle:
    """What every cascaded estimate records besides its values: ``t_s``; ``valid``; ``reason`` why
    the cycle is invalid ("" when valid); ``sensors``: the decoded CAN features in the mapping's
    order, ``stale`` their flags, ``input_age_s`` the oldest input's age, ``window_fill`` the rows in
    the window. A subclass adds the outputs, then the physical models' outputs, in that order."""

    t_s: float
    valid: bool
    reason: str
    sensors: np.ndarray
    stale: np.ndarray
    input_age_s: float
    window_fill: int


@dataclass
class HybridEstimate(CascadeCycle):
    """One cycle. ``sideslip_rad``/``yaw_rate_rads``: the LSTM's output when ``valid``, else the last
    valid estimate held (NaN before the first). ``sideslip_pm_rad``/``yaw_rate_pm_rads``: the
    physical models' outputs this cycle (NaN when they did not run). The rest: :class:`CascadeCycle`."""

    sideslip_rad: float
    yaw_rate_rads: float
    sideslip_pm_rad: float
    yaw_rate_pm_rads: float


def blend_residual(physics: Any, residual: Any, limits: Any, weight: Any = 1.0) -> np.ndarray:
    """The cascade's estimate: ``physics + weight · clip(residual, −limits, +limits)``, per quantity
    (arrays broadcast: (..., 2) physics and residual, (2,) limits, a scalar or (..., 1) weight in
    [0, 1]). The limits bound what the network may ever add (1.5 × the largest correction it was
    trained on); ``weight`` is the confidence in the correction (0: the physics alone)."""
    limits = np.asarray(limits, dtype=np.float64)
    weight = np.clip(np.asarray(weight, dtype=np.float64), 0.0, 1.0)
    return np.asarray(physics, np.float64) + weight * np.clip(np.asarray(residual, np.float64), -limits, limits)


def manifest_physics(model: Any, key: str, what: str) -> dict[str, Any]:
    """``training.physics[key]`` of the bundle's manifest: the physical models' constants."""
    manifest = getattr(model, "manifest", None)
    raw = getattr(manifest, "raw", None) or {}
    physics = (raw.get("training") or {}).get("physics") or {}
    if key not in physics:
        raise EdgeValueError(f"the bundle's manifest has no training.physics.{key} ({what}); build it with "
                             "export.recipes.hybrid_estimator or pass physics=... to the app")
    return physics[key]


def physics_constants(model: Any) -> VehicleConstants:
    """The vehicle constants stored in the bundle's manifest (``training.physics.vehicle``)."""
    return VehicleConstants.from_dict(manifest_physics(model, "vehicle", "the vehicle models' constants"))


class CascadedEstimator(CanEstimator):
    """Seed 003's cascade on the device: a physical model stepped on this cycle's CAN signals, its
    outputs and the signals appended as one row to a rolling window, the LSTM run on the window.

    A subclass names ``physics_features`` (the physical model's outputs: model input features and
    the slot's extra fields), ``physics_inputs`` (the mapping features it steps on) and
    ``speed_feature``, and implements :meth:`_physics_from_constants`, :meth:`_constants_from_model`,
    :meth:`_reset_physics` and :meth:`_step_physics`. ``physics``: the constants (default: the
    bundle's manifest). ``speed_range_mps``: the envelope of valid estimates (default the
    subclass's trained range). The other options are
    :class:`~edge.apps.can_estimator.CanEstimator`'s.
    """

    physics_features: tuple[str, ...] = ()
    physics_inputs: tuple[str, ...] = ()
    speed_feature = ""
    #: The app's :class:`CascadeCycle` subclass: its own fields are the outputs' values, then the physics'.
    estimate_type: type = CascadeCycle
    default_speed_range_mps: tuple[float, float] = (0.0, math.inf)

    def __init__(self, model: Any, source: Any, *, physics: Any = None,
                 speed_range_mps: tuple[float, float] | None = None, **options: Any):
        have = list(source.feature_names)
        for needed in (*self.physics_inputs, self.speed_feature):
            if needed not in have:
                raise EdgeValueError(f"the physical models need {needed!r} from the CAN mapping's features {have}")
        super().__init__(model, source, have, **options)
        self._value_fields = [f.name for f in fields(self.estimate_type)][len(fields(CascadeCycle)):]
        lo, hi = speed_range_mps if speed_range_mps is not None else self.default_speed_range_mps
        if not lo < hi:
            raise EdgeValueError(f"speed_range_mps must be (low, high) with low < high, got {speed_range_mps}")
        self.speed_range_mps = (float(lo), float(hi))
        self._physics_from_bundle = physics is None
        self.physics = self._physics_from_constants(physics if physics is not None else self._constants_from_model(model))

        shape = tuple(model.inputs[0].shape)
        wanted = list(model.inputs[0].feature_names or ())
        if len(shape) != 3 or shape[0] != 1 or shape[2] != len(wanted):
            raise EdgeValueError(f"{type(self).__name__} expects a (1, window, features) input with feature names, got "
                                 f"shape {shape} and {len(wanted)} names")
        self.window = int(shape[1])
        pf = self.physics_features
        missing = [f for f in wanted if f not in have and f not in pf]
        if missing or not all(f in wanted for f in pf):
            raise EdgeValueError(
                f"the model's input features {wanted} must be {list(pf)} and features of the CAN mapping "
                f"{have}; missing from the mapping: {missing}. Name each sensor feature in the mapping file's 'features'.")
        self.feature_names = self.signal_names
        self.model_features = tuple(wanted)
        # the row = [physics..., sensors...] gathered by one index array: physics first, then the mapping's
        self._row_index = np.array([pf.index(f) if f in pf else len(pf) + have.index(f) for f in wanted], dtype=int)
        self._inputs = [have.index(f) for f in self.physics_inputs]
        self._speed = have.index(self.speed_feature)
        self._full_row = np.empty(len(pf) + len(have), dtype=np.float64)
        self._x = np.zeros((1, self.window, len(wanted)), dtype=np.float32)
        self._fill = 0
        self._needs_reset = True
        self._nan_physics = (math.nan,) * len(pf)
        self._pm: tuple[float, ...] = self._nan_physics  # this cycle's physics outputs (NaN: not run)
        self.physics_resets = 0

    # ---- what a subclass provides --------------------------------------------------------------
    def _constants_from_model(self, model: Any) -> Any:
        """The physical models' constants from the bundle's manifest."""
        raise NotImplementedError

    def _physics_from_constants(self, constants: Any) -> Any:
        """A fresh physical model (with ``.constants``) stepped every ``self.period_s``."""
        raise NotImplementedError

    def _reset_physics(self, *inputs: float) -> None:
        """Re-initialise the physical model for this cycle's ``physics_inputs`` (after a gap)."""
        raise NotImplementedError

    def _step_physics(self, *inputs: float) -> tuple[float, ...]:
        """One cycle of the physical model: its ``physics_features`` values."""
        raise NotImplementedError

    # ---- the cycle ------------------------------------------------------------------------------
    def _on_gap(self) -> None:
        # the models do not run; the next good cycle re-initialises them and refills the window
        self._needs_reset = True
        self._fill = 0
        self._pm = self._nan_physics

    def _model_input(self, signals: np.ndarray) -> tuple[str, str, Any]:
        inputs = [float(signals[i]) for i in self._inputs]
        if self._needs_reset:
            self._reset_physics(*inputs)
            self.physics_resets += 1
            self._needs_reset = False
        self._pm = pm = self._step_physics(*inputs)
        row = self._full_row
        n = len(pm)
        row[:n] = pm
        row[n:] = signals
        window = self._x[0]
        window[:-1] = window[1:]      # numpy copies overlapping slices correctly
        window[-1] = row[self._row_index]
        self._fill = min(self._fill + 1, self.window)
        if self._fill < self.window:
            return "window filling", f"window filling ({self._fill}/{self.window} rows)", None
        speed = float(signals[self._speed])
        lo, hi = self.speed_range_mps  # checked after the physics stepped: the window keeps rolling outside it
        if not lo <= speed <= hi:
            return "speed out of range", f"speed {speed:.2f} m/s outside the trained range {lo:g}..{hi:g} m/s", None
        return "", "", self._x

    def _slot_extras(self) -> tuple[float, ...]:
        return self._pm

    def _on_model_swap(self) -> None:
        if not self._physics_from_bundle:
            return
        constants = self._constants_from_model(self.model)
        if constants != self.physics.constants:  # another vehicle: restart the physics with its constants
            self.physics = self._physics_from_constants(constants)
            self._on_gap()

    def summary(self) -> dict[str, Any]:
        return {**super().summary(), "physics_resets": self.physics_resets}

    def _estimate(self, now: float, values: tuple[float, ...], valid: bool, reason: str, signals: np.ndarray,
                  stale: np.ndarray, input_age_s: float) -> CascadeCycle:
        return self.estimate_type(now, valid, reason, signals.astype(np.float64), stale.copy(), input_age_s, self._fill,
                                  **dict(zip(self._value_fields, (*values, *self._pm), strict=True)))


class HybridEstimator(CascadedEstimator):
    """Sideslip + yaw rate from CAN at the model's rate; see the module docstring for the cycle.

    ``model``: an ``edge.runtime`` model with one (1, window, F) input whose feature names are
    :data:`PHYSICS_FEATURES` and features of the source's mapping, and one output with the
    corrections :data:`RESIDUAL_NAMES` (bounded by the manifest's ``training.physics.residual_limits``).
    ``source``: a ``CanSource`` whose mapping has ``outputs`` for :data:`OUTPUT_NAMES` and
    ``estimate_valid``; every feature of its mapping is an input (stale, NaN: no estimate).
    ``physics``: the :class:`~edge.apps.hybrid_physics.VehicleConstants` (default: the bundle's).
    ``writer``: an optional SlotWriter with :data:`SLOT_FIELDS`. ``speed_range_mps``: the envelope
    of valid estimates (default 5–30 m/s: the training grid spans 20–100 km/h). The other options
    (``clock``, ``rate_hz``, ``recover_after``, ``reloader``, ``own_writer``…) are
    :class:`~edge.apps.can_estimator.CanEstimator`'s.
    """

    app_name = "hybrid estimator"
    estimate_type = HybridEstimate
    _physics_fallback = False  # set while an out-of-envelope cycle publishes (see _invalid)
    output_names = OUTPUT_NAMES
    extra_slot_fields = PHYSICS_FEATURES
    physics_features = PHYSICS_FEATURES
    physics_inputs = (STEER, SPEED, LATERAL)
    speed_feature = SPEED
    default_speed_range_mps = (5.0, 30.0)

    def __init__(self, model: Any, source: Any, **options: Any):
        super().__init__(model, source, **options)
        self.gate = ConsistencyGate(self.period_s)
        self.innovation_gate = InnovationGate(self.period_s)
        self.gate_weights = (1.0, 1.0)  # the last cycle's (w_β, w_r): the smaller of the two gates' weights
        self._gate_ay, self._gate_vx = self.model_features.index(LATERAL), self.model_features.index(SPEED)

    def _constants_from_model(self, model: Any) -> VehicleConstants:
        return physics_constants(model)

    def _bind_outputs(self, model: Any) -> None:
        """The model outputs :data:`RESIDUAL_NAMES`, the corrections; the manifest bounds them
        (``training.physics.residual_limits``)."""
        out_names = list(model.outputs[0].feature_names or ())
        missing = [n for n in RESIDUAL_NAMES if n not in out_names]
        if missing:
            raise EdgeValueError(f"the model's outputs {out_names} must include the corrections {list(RESIDUAL_NAMES)}; "
                                 "rebuild the bundle with export.recipes.hybrid_estimator")
        self._out_index = [out_names.index(n) for n in RESIDUAL_NAMES]
        limits = manifest_physics(model, "residual_limits", "the bound on the network's corrections")
        self._residual_limits = np.array([float(limits[n]) for n in RESIDUAL_NAMES])

    def _invalid(self, now: float, kind: str, reason: str, signals: np.ndarray, stale: np.ndarray,
                 oldest_age: float) -> HybridEstimate:
        # outside the training envelope the network is not trusted, but the physics ran on good inputs:
        # CAN carries the physics alone (flagged invalid: not the trained estimate), not a held value
        self._physics_fallback = kind == "out of envelope"
        self.gate.reset()  # no network output this cycle: the gate's integrals restart with the next one
        try:
            return super()._invalid(now, kind, reason, signals, stale, oldest_age)
        finally:
            self._physics_fallback = False

    def _invalid_outputs(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        on_can, in_slot = super()._invalid_outputs()
        if getattr(self, "_physics_fallback", False):
            return tuple(self._pm), in_slot
        return on_can, in_slot

    def _on_model_swap(self) -> None:
        self._bind_outputs(self.model)  # a new bundle may bound its corrections differently
        super()._on_model_swap()

    def _infer(self, x: Any) -> tuple[float, ...]:
        """This cycle's physics plus the network's bounded correction weighted by the confidence gates
        (:func:`blend_residual`; per quantity the smaller weight of :class:`ConsistencyGate` on this
        cycle's a_y and v_x and of :class:`InnovationGate` on the observer's averaged NIS)."""
        y = self.model(x)
        residual = np.array([float(y[0, i]) for i in self._out_index])
        physics = np.array(self._pm, dtype=np.float64)
        corrected = blend_residual(physics, residual, self._residual_limits)
        row = x[0, -1]
        consistency = self.gate.step(self._pm[0], self._pm[1], float(corrected[0]), float(corrected[1]),
                                     float(row[self._gate_ay]), float(row[self._gate_vx]))
        innovation = self.innovation_gate.weights()
        self.gate_weights = (min(consistency[0], innovation[0]), min(consistency[1], innovation[1]))
        out = blend_residual(physics, residual, self._residual_limits, np.array(self.gate_weights))
        return float(out[0]), float(out[1])

    def _on_gap(self) -> None:
        self.gate.reset()
        super()._on_gap()

    def _physics_from_constants(self, constants: VehicleConstants) -> VehiclePhysics:
        return VehiclePhysics(constants, self.period_s)

    def _reset_physics(self, steer: float, speed: float, lat: float) -> None:
        self.physics.reset(steer, speed, lat)
        self.innovation_gate.reset()  # the NIS average belongs to the observer's run: it restarts with it

    def _step_physics(self, steer: float, speed: float, lat: float) -> tuple[float, float]:
        out = self.physics.step(steer, speed, lat)
        self.innovation_gate.update(self.physics.nis)  # every cycle the physics steps, network or not
        return out



def open_hybrid_estimator(bundle: Any, bus: Any, mapping: Any, *, slot_label: str = "hybrid_estimate",
                          **options: Any) -> HybridEstimator:
    """Build the app from a bundle path, a flash target directory (hot reload) or a loaded model, a
    ``can.BusABC`` and a mapping; see :func:`~edge.apps.can_estimator.open_can_estimator` for the
    options (``db``, ``clock``, ``backend``, ``slot_name``, ``with_slot``, ``stale_periods`` = 2.5
    model periods, ``reload_options``) and :class:`HybridEstimator` for the app's own."""
    return open_can_estimator(HybridEstimator, bundle, bus, mapping, slot_label=slot_label, **options)
