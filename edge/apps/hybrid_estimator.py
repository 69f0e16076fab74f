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
   (single-track sideslip β_PM, yaw-moment-balance yaw rate r_PM) with this cycle's δ, v_x, a_y,
   append the row [physics outputs, sensors] (in the bundle's feature order) to the model's window;
   when the window is full and v_x is inside ``speed_range_mps`` (the trained envelope), run the LSTM
   and publish ``HYBRID_ESTIMATE`` {SideslipAngle, YawRate, EstimateValid = 1} and the slot
   (``sideslip_rad``, ``yaw_rate_rads``, ``sideslip_pm_rad``, ``yaw_rate_pm_rads``, ``valid`` = 1);
3. **otherwise the model is not run**: ``HYBRID_ESTIMATE`` carries the last valid estimate *held*
   with ``EstimateValid = 0``, the slot NaN estimates with ``valid`` = 0 (the physics values are
   kept in the slot while the models still run, e.g. while the window fills). After a stale or
   non-finite input the physical models are *re-initialised* on the first good cycle — the
   single-track model in its steady state for the current δ and v, the yaw integrator at a_y/v (a
   steady turn), so no integrator carries the outage's gap — and the window refills, so estimates
   resume ``window`` cycles (0.2 s) after the inputs do. No window ever mixes rows from before and
   after an outage.

The loop's safe action (on every exit) publishes one last invalid frame and NaN slot values.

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

import argparse
import json
import logging
import math
import os
import sys
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from edge.apps.hybrid_physics import VehicleConstants, VehiclePhysics
from edge.apps.van_estimator import EstimatorStats
from edge.clock import Clock, MonotonicClock
from edge.errors import EdgeError, EdgeValueError

log = logging.getLogger("edge.apps.hybrid")

#: The estimate's slot fields (SlotWriter), in order.
SLOT_FIELDS = ("sideslip_rad", "yaw_rate_rads", "sideslip_pm_rad", "yaw_rate_pm_rads", "valid")
#: The model's outputs (and the mapping's output names) this app publishes.
OUTPUT_NAMES = ("sideslip_rad", "yaw_rate_rads")
#: Model input features computed on the device by the physical models, not read from CAN.
PHYSICS_FEATURES = ("sideslip_pm_rad", "yaw_rate_pm_rads")
#: The sensor features the physical models step on.
STEER, SPEED, LATERAL = "road_wheel_angle_rad", "vx_mps", "ay_mps2"
VALID_OUTPUT = "estimate_valid"
DEFAULT_BUNDLE = os.path.join("models", "hybrid_estimator.edgebundle")


@dataclass
class HybridEstimate:
    """One cycle. ``sideslip_rad``/``yaw_rate_rads``: the LSTM's output when ``valid``, else the last
    valid estimate held (NaN before the first). ``sideslip_pm_rad``/``yaw_rate_pm_rads``: the
    physical models' outputs this cycle (NaN when they did not run). ``sensors``: the decoded CAN
    features in the mapping's order, ``stale`` their flags, ``input_age_s`` the oldest input's age,
    ``window_fill`` the rows in the window, ``reason`` why the cycle is invalid ("" when valid)."""

    t_s: float
    sideslip_rad: float
    yaw_rate_rads: float
    sideslip_pm_rad: float
    yaw_rate_pm_rads: float
    valid: bool
    reason: str
    sensors: np.ndarray
    stale: np.ndarray
    input_age_s: float
    window_fill: int


def physics_constants(model: Any) -> VehicleConstants:
    """The vehicle constants stored in the bundle's manifest (``training.physics.vehicle``)."""
    manifest = getattr(model, "manifest", None)
    raw = getattr(manifest, "raw", None) or {}
    physics = (raw.get("training") or {}).get("physics") or {}
    if "vehicle" not in physics:
        raise EdgeValueError("the bundle's manifest has no training.physics.vehicle (the physical models' constants); "
                             "build it with export.recipes.hybrid_estimator or pass physics=VehicleConstants(...)")
    return VehicleConstants.from_dict(physics["vehicle"])


class HybridEstimator:
    """Sideslip + yaw rate from CAN at the model's rate; see the module docstring for the cycle.

    ``model``: an ``edge.runtime`` model with one (1, window, F) input whose feature names are
    :data:`PHYSICS_FEATURES` and features of the source's mapping, and one output with
    :data:`OUTPUT_NAMES`. ``source``: a ``CanSource`` whose mapping has ``outputs`` for those and
    ``estimate_valid``. ``physics``: the :class:`~edge.apps.hybrid_physics.VehicleConstants`
    (default: the bundle's). ``writer``: an optional SlotWriter with :data:`SLOT_FIELDS`.
    ``speed_range_mps``: the envelope of valid estimates (the training grid spans 20–100 km/h).
    """

    def __init__(
        self,
        model: Any,
        source: Any,
        *,
        writer: Any = None,
        clock: Clock | None = None,
        rate_hz: float | None = None,
        physics: VehicleConstants | None = None,
        speed_range_mps: tuple[float, float] = (5.0, 30.0),
        own_writer: bool = False,
    ):
        self._source = None
        self._writer = None
        self.model = model
        self.clock = clock if clock is not None else getattr(source, "clock", None) or MonotonicClock()
        if getattr(source, "clock", self.clock) is not self.clock:
            raise EdgeValueError("HybridEstimator: the clock must be the CanSource's clock (one time axis ages the inputs)")
        manifest = getattr(model, "manifest", None)
        rate = rate_hz if rate_hz is not None else (manifest.rate_hz if manifest is not None and manifest.rate_hz else None)
        if not rate or not (rate > 0 and math.isfinite(rate)):
            raise EdgeValueError(f"HybridEstimator needs a rate: the bundle has none ({rate!r}); pass rate_hz")
        self.rate_hz = float(rate)
        self.period_s = 1.0 / self.rate_hz
        lo, hi = speed_range_mps
        if not lo < hi:
            raise EdgeValueError(f"speed_range_mps must be (low, high) with low < high, got {speed_range_mps}")
        self.speed_range_mps = (float(lo), float(hi))
        self.physics = VehiclePhysics(physics if physics is not None else physics_constants(model), self.period_s)

        inputs, outputs = model.inputs, model.outputs
        if len(inputs) != 1 or len(outputs) != 1:
            raise EdgeValueError(f"HybridEstimator expects a model with one input and one output, got {len(inputs)} and {len(outputs)}")
        shape = tuple(inputs[0].shape)
        wanted = list(inputs[0].feature_names or ())
        if len(shape) != 3 or shape[0] != 1 or shape[2] != len(wanted):
            raise EdgeValueError(f"HybridEstimator expects a (1, window, features) input with feature names, got shape "
                                 f"{shape} and {len(wanted)} names")
        self.window = int(shape[1])
        have = list(source.feature_names)
        for needed in (STEER, SPEED, LATERAL):
            if needed not in have:
                raise EdgeValueError(f"the physical models need {needed!r} from the CAN mapping's features {have}")
        missing = [f for f in wanted if f not in have and f not in PHYSICS_FEATURES]
        if missing or not all(f in wanted for f in PHYSICS_FEATURES):
            raise EdgeValueError(
                f"the model's input features {wanted} must be {list(PHYSICS_FEATURES)} and features of the CAN mapping "
                f"{have}; missing from the mapping: {missing}. Name each sensor feature in the mapping file's 'features'.")
        self.feature_names = tuple(have)
        self.model_features = tuple(wanted)
        # the row = [physics..., sensors...] gathered by one index array: physics first, then the mapping's
        self._row_index = np.array([PHYSICS_FEATURES.index(f) if f in PHYSICS_FEATURES else
                                    len(PHYSICS_FEATURES) + have.index(f) for f in wanted], dtype=int)
        self._steer, self._speed, self._lat = have.index(STEER), have.index(SPEED), have.index(LATERAL)
        out_names = list(outputs[0].feature_names or ())
        try:
            self._out_index = [out_names.index(n) for n in OUTPUT_NAMES]
        except ValueError:
            raise EdgeValueError(f"the model's outputs {out_names} must include {list(OUTPUT_NAMES)}") from None
        missing_out = [n for n in (*OUTPUT_NAMES, VALID_OUTPUT) if n not in source.mapping.outputs]
        if missing_out:
            raise EdgeValueError(f"the CAN mapping's outputs lack {missing_out}; it has {list(source.mapping.outputs)}")
        if writer is not None and tuple(writer.fields) != SLOT_FIELDS:
            raise EdgeValueError(f"the estimate slot must have fields {list(SLOT_FIELDS)}, got {list(writer.fields)}")

        self._raw = np.empty(len(have), dtype=np.float32)
        self._full_row = np.empty(len(PHYSICS_FEATURES) + len(have), dtype=np.float64)
        self._x = np.zeros((1, self.window, len(wanted)), dtype=np.float32)
        self._fill = 0
        self._needs_reset = True
        self._held = (math.nan, math.nan)
        self._valid = False
        self._was_ever_valid = False
        self._own_writer = own_writer
        self.stats = EstimatorStats()
        self.physics_resets = 0
        self.last: HybridEstimate | None = None
        self._source = source
        self._writer = writer

    # ---- lifecycle ---------------------------------------------------------------------------
    @property
    def source(self) -> Any:
        return self._source

    @property
    def writer(self) -> Any:
        return self._writer

    def close(self) -> None:
        """Close the source (the caller owns its bus) and, if owned, the writer. Safe to call twice."""
        source, self._source = self._source, None
        writer, self._writer = self._writer, None
        if source is not None:
            source.close()
        if writer is not None and self._own_writer:
            writer.close()

    def __enter__(self) -> "HybridEstimator":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- one cycle ---------------------------------------------------------------------------
    def step(self, tick: Any = None) -> HybridEstimate:
        """One estimator cycle (see the module docstring). ``tick`` (a loop Tick) is not needed."""
        source = self._source
        if source is None:
            raise EdgeValueError("HybridEstimator is closed; create a new one")
        self.stats.cycles += 1
        source.poll()
        now = self.clock.now()
        raw, stale = source.features(self._raw)
        sensors = raw.astype(np.float64)
        oldest_age = now - min(source.value(name).t_s for name in self.feature_names)

        kind, reason = self._input_problem(sensors, stale, source)
        if kind:  # the models do not run; the next good cycle re-initialises them and refills the window
            self._needs_reset = True
            self._fill = 0
            return self._invalid(now, kind, reason, sensors, stale, oldest_age, math.nan, math.nan)

        steer, speed, lat = float(sensors[self._steer]), float(sensors[self._speed]), float(sensors[self._lat])
        if self._needs_reset:
            self.physics.reset(steer, speed, lat)
            self.physics_resets += 1
            self._needs_reset = False
        beta_pm, r_pm = self.physics.step(steer, speed, lat)
        row = self._full_row
        row[0], row[1] = beta_pm, r_pm
        row[len(PHYSICS_FEATURES):] = sensors
        window = self._x[0]
        window[:-1] = window[1:]      # numpy copies overlapping slices correctly
        window[-1] = row[self._row_index]
        self._fill = min(self._fill + 1, self.window)

        if self._fill < self.window:
            return self._invalid(now, "window filling", f"window filling ({self._fill}/{self.window} rows)",
                                 sensors, stale, oldest_age, beta_pm, r_pm)
        lo, hi = self.speed_range_mps
        if not lo <= speed <= hi:
            return self._invalid(now, "speed out of range", f"speed {speed:.2f} m/s outside the trained range {lo:g}..{hi:g} m/s",
                                 sensors, stale, oldest_age, beta_pm, r_pm)
        try:
            y = self.model(self._x)
        except EdgeError as exc:  # a backend failure: this cycle has no estimate
            self.stats.model_errors += 1
            return self._invalid(now, "model error", f"model error: {exc}", sensors, stale, oldest_age, beta_pm, r_pm)
        beta, r = float(y[0, self._out_index[0]]), float(y[0, self._out_index[1]])
        if not (math.isfinite(beta) and math.isfinite(r)):
            self.stats.model_errors += 1
            return self._invalid(now, "model error", "model output not finite", sensors, stale, oldest_age, beta_pm, r_pm)
        self.stats.estimates += 1
        if not self._valid:
            if self._was_ever_valid:
                self.stats.recoveries += 1
                log.info("hybrid estimator: estimates valid again (recovery %d)", self.stats.recoveries)
            self._valid = self._was_ever_valid = True
        self._held = (beta, r)
        self._publish(beta, r, True)
        if self._writer is not None:
            self._writer.write_values((beta, r, beta_pm, r_pm, 1.0), stamp_s=now - oldest_age)
        self.last = HybridEstimate(now, beta, r, beta_pm, r_pm, True, "", sensors, stale.copy(), oldest_age, self._fill)
        return self.last

    def _input_problem(self, x: np.ndarray, stale: np.ndarray, source: Any) -> tuple[str, str]:
        if stale.any():
            names = [n for n, s in zip(self.feature_names, stale) if s]
            never = [n for n, v in zip(self.feature_names, x) if not math.isfinite(float(v))]
            if never and len(never) == len(names):
                return "no frame yet", "no frame yet for " + ", ".join(never)
            return "stale input", "stale input " + ", ".join(names)
        if not np.isfinite(x).all():
            return "non-finite input", "non-finite input " + ", ".join(
                n for n, v in zip(self.feature_names, x) if not math.isfinite(float(v)))
        if getattr(source, "bus_off", False):
            return "bus-off", "CAN bus-off: " + str(getattr(source, "last_error", ""))
        return "", ""

    def _invalid(self, now: float, kind: str, reason: str, sensors: np.ndarray, stale: np.ndarray, oldest_age: float,
                 beta_pm: float, r_pm: float) -> HybridEstimate:
        stats = self.stats
        stats.invalid_cycles += 1
        stats.reasons[kind] = stats.reasons.get(kind, 0) + 1
        if self._valid or stats.invalid_events == 0:
            stats.invalid_events += 1
            if self._valid:
                log.warning("hybrid estimator: estimates invalid: %s (last valid values held on CAN, flagged invalid)", reason)
        self._valid = False
        self._publish_held_invalid()
        if self._writer is not None:
            self._writer.write_values((math.nan, math.nan, beta_pm, r_pm, 0.0))
        self.last = HybridEstimate(now, self._held[0], self._held[1], beta_pm, r_pm, False, reason, sensors,
                                   stale.copy(), oldest_age, self._fill)
        return self.last

    def _publish_held_invalid(self) -> None:
        beta, r = self._held
        self._publish(0.0 if math.isnan(beta) else beta, 0.0 if math.isnan(r) else r, False)

    def publish_invalid(self) -> None:
        """The loop's safe action: the held estimate on CAN flagged invalid, NaN everywhere in the slot."""
        if self._source is None:
            return
        self._publish_held_invalid()
        if self._writer is not None:
            self._writer.write_values((math.nan, math.nan, math.nan, math.nan, 0.0))

    def _publish(self, beta: float, r: float, valid: bool) -> None:
        ok = self._source.publish({"sideslip_rad": beta, "yaw_rate_rads": r, VALID_OUTPUT: 1.0 if valid else 0.0})
        if ok:
            self.stats.published += 1
        else:
            self.stats.publish_failures += 1

    # ---- running -----------------------------------------------------------------------------
    def run(self, *, duration_s: float | None = None, cycles: int | None = None, realtime: Any = None, step: Any = None):
        """Run at the model's rate in a :class:`~edge.control.loop.FixedRateLoop` on this app's clock
        until ``duration_s``/``cycles`` or a stop; returns the loop's stats. ``step`` replaces
        :meth:`step` (a HIL rig wraps it to record the plant's truth alongside)."""
        from edge.control.loop import FixedRateLoop

        loop = FixedRateLoop(self.period_s, step or self.step, clock=self.clock, safe_action=self.publish_invalid,
                             realtime=realtime, name="hybrid-estimator")
        return loop.run(duration_s=duration_s, cycles=cycles)


def open_hybrid_estimator(
    bundle: Any,
    bus: Any,
    mapping: Any,
    *,
    db: Any = None,
    clock: Clock | None = None,
    backend: str = "auto",
    slot_name: str | None = None,
    with_slot: bool = True,
    stale_periods: float = 2.5,
    **kwargs: Any,
) -> HybridEstimator:
    """Build the app from a bundle path (or a loaded model), a ``can.BusABC`` and a mapping (path or
    SignalMapping; ``db`` defaults to the DBC it names). Inputs go stale after ``stale_periods``
    model periods. With ``with_slot`` an owned SlotWriter (``slot_name`` or a fresh name) is made."""
    from edge.drivers.can_source import CanSource, SignalMapping, load_database, load_mapping

    clock = clock if clock is not None else MonotonicClock()
    if isinstance(mapping, (str, os.PathLike)):
        mapping = load_mapping(str(mapping))
    if not isinstance(mapping, SignalMapping):
        raise EdgeValueError(f"mapping: expected a path or a SignalMapping, got {type(mapping).__name__}")
    if db is None:
        if not mapping.dbc:
            raise EdgeValueError("the mapping names no 'dbc' file; pass db= (a cantools database) or add \"dbc\" to the mapping")
        db = load_database(mapping.dbc)
    if isinstance(bundle, (str, os.PathLike)):
        from edge.runtime import load

        model = load(bundle, backend=backend, num_threads=1)
    else:
        model = bundle
    rate = kwargs.get("rate_hz") or (model.manifest.rate_hz if getattr(model, "manifest", None) is not None else None)
    if not rate:
        raise EdgeValueError("the bundle has no rate_hz; pass rate_hz=")
    source = CanSource(bus, db, mapping, clock=clock, stale_after_s=stale_periods / float(rate))
    writer = None
    try:
        if with_slot:
            from edge.control.handoff import SlotWriter

            writer = SlotWriter(SLOT_FIELDS, name=slot_name, clock=clock, label="hybrid_estimate")
        return HybridEstimator(model, source, writer=writer, clock=clock, own_writer=True, **kwargs)
    except BaseException:
        source.close()
        if writer is not None:
            writer.close()
        raise


# --------------------------------------------------------------------------------------------------
# ``edge run hybrid``
# --------------------------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bundle", nargs="?", default=DEFAULT_BUNDLE, help=f"the estimator bundle (default {DEFAULT_BUNDLE})")
    parser.add_argument("--sim", action="store_true", help="run against the HIL (hil_sim.rigs.hybrid): plant, virtual ECU, edge_sim CAN")
    parser.add_argument("--mapping", help="CAN mapping JSON (features, outputs, dbc); --sim uses the shipped hybrid mapping")
    parser.add_argument("--dbc", help="DBC file (default: the one the mapping names)")
    parser.add_argument("--interface", default="socketcan", help="python-can interface (default socketcan)")
    parser.add_argument("--channel", default="can0", help="CAN channel (default can0)")
    parser.add_argument("--backend", default="auto", help="auto | onnx | tflite (default auto: INT8 TFLite when available)")
    parser.add_argument("--duration", type=float, default=None, help="seconds to run (default: until Ctrl-C; --sim: the manoeuvre)")
    parser.add_argument("--slot", default=None, help="shared-memory slot name for the estimate (default: a fresh name)")
    parser.add_argument("--manoeuvre", default="iso_dlc_90kmh", help="--sim: the held-out manoeuvre to drive")
    parser.add_argument("--frame-loss", default=None, metavar="ONSET:DURATION[:P]",
                        help="--sim: drop HYBRID_IMU frames from ONSET s for DURATION s with probability P (default 1)")
    parser.add_argument("--plot", default=None, help="--sim: write true vs physics vs hybrid sideslip and yaw rate to this PNG")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")


def run(args: argparse.Namespace) -> int:
    if args.sim:
        from hil_sim.rigs.hybrid import run_from_args  # the HIL wiring lives in hil_sim, imported only for --sim

        return run_from_args(args)
    if not args.mapping:
        raise EdgeValueError("edge run hybrid: --mapping is required on a device (the JSON that maps your DBC's signals to the model's features)")
    from edge.drivers.can_source import load_database, open_can_bus

    bus = open_can_bus(args.interface, args.channel)
    try:
        db = load_database(args.dbc) if args.dbc else None
        with open_hybrid_estimator(args.bundle, bus, args.mapping, db=db, backend=args.backend, slot_name=args.slot) as app:
            print(f"edge run hybrid: {app.model.selection.backend} {app.model.selection.artifact} at {app.rate_hz:g} Hz, "
                  f"window {app.window}; estimate slot {app.writer.name!r}", file=sys.stderr, flush=True)
            loop_stats = app.run(duration_s=args.duration)
            result = {"loop": str(loop_stats), "estimator": app.stats.as_dict(), "physics_resets": app.physics_resets}
    finally:
        bus.shutdown()
    print(json.dumps(result, indent=2) if args.json else f"{result['loop']}\n{result['estimator']}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="edge run hybrid", description="the cascaded hybrid sideslip + yaw-rate estimator")
    add_arguments(parser)
    return run(parser.parse_args(argv))
