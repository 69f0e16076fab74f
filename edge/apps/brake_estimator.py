"""The EV's sensorless brake-pressure estimator on the device: CAN in, features, the model at 100 Hz, CAN and a slot out.

:class:`BrakeEstimator` is handed its CAN source (a :class:`~edge.drivers.can_source.CanSource` over
the EV's bus, DBC and the ``ev_dyno`` mapping), its model (``edge.runtime.load`` of
``models/brake_pressure.edgebundle``) and its clock; :meth:`BrakeEstimator.run` drives
:meth:`BrakeEstimator.step` from a :class:`~edge.control.loop.FixedRateLoop` at the bundle's rate.
The model's input feature names say which features it was trained on
(:class:`~edge.apps.brake_features.WindowFeatures`: raw signals plus running mean/std over the last
N samples); their 0..1 scaling is the bundle's ``minmax`` normalisation, applied inside the model
call. Each cycle:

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
(on every exit) publishes one last invalid frame and NaN slot value.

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

import argparse
import json
import logging
import math
import os
import sys
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from edge.apps.brake_features import TrainedRange, WindowFeatures
from edge.apps.van_estimator import EstimatorStats
from edge.clock import Clock, MonotonicClock
from edge.errors import EdgeError, EdgeValueError

log = logging.getLogger("edge.apps.ev_brake")

#: The estimate's slot fields (SlotWriter), in order.
SLOT_FIELDS = ("brake_pressure_mpa", "valid")
OUTPUT_NAME = "brake_pressure_mpa"
VALID_OUTPUT = "estimate_valid"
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


class BrakeEstimator:
    """Wheel-cylinder pressure from CAN at the model's rate; see the module docstring for the cycle.

    ``model``: an ``edge.runtime`` model with one input whose ``feature_names`` follow
    :mod:`edge.apps.brake_features` (and whose raw signals the source's mapping provides) and one
    output with ``brake_pressure_mpa``. ``source``: a ``CanSource`` whose mapping has ``outputs`` for
    ``brake_pressure_mpa`` and ``estimate_valid``. ``writer``: an optional
    :class:`~edge.control.handoff.SlotWriter` with :data:`SLOT_FIELDS`. ``clock`` must be the
    source's clock. ``rate_hz`` defaults to the bundle's rate (the windows count samples at it).
    ``range_margin``: how far (fraction of the training range) a raw signal may lie outside the
    training min..max before the estimate is flagged invalid; None disables the check.
    """

    def __init__(
        self,
        model: Any,
        source: Any,
        *,
        writer: Any = None,
        clock: Clock | None = None,
        rate_hz: float | None = None,
        recover_after: int = 1,
        range_margin: float | None = 0.1,
        own_writer: bool = False,
    ):
        self._source = None
        self._writer = None
        self.model = model
        self.clock = clock if clock is not None else getattr(source, "clock", None) or MonotonicClock()
        if getattr(source, "clock", self.clock) is not self.clock:
            raise EdgeValueError("BrakeEstimator: the clock must be the CanSource's clock (one time axis ages the inputs)")
        manifest = getattr(model, "manifest", None)
        rate = rate_hz if rate_hz is not None else (manifest.rate_hz if manifest is not None and manifest.rate_hz else None)
        if not rate or not (rate > 0 and math.isfinite(rate)):
            raise EdgeValueError(f"BrakeEstimator needs a rate: the bundle has none ({rate!r}); pass rate_hz")
        if manifest is not None and manifest.rate_hz and abs(float(rate) - manifest.rate_hz) > 1e-9:
            raise EdgeValueError(f"rate_hz {rate} differs from the bundle's {manifest.rate_hz} Hz: the running windows "
                                 "count samples at the rate the model was trained at")
        self.rate_hz = float(rate)
        self.period_s = 1.0 / self.rate_hz
        if recover_after < 1:
            raise EdgeValueError(f"recover_after must be >= 1 cycle, got {recover_after}")
        self.recover_after = int(recover_after)

        inputs, outputs = model.inputs, model.outputs
        if len(inputs) != 1 or len(outputs) != 1:
            raise EdgeValueError(f"BrakeEstimator expects a model with one input and one output, got {len(inputs)} and {len(outputs)}")
        self.features = WindowFeatures.from_names(inputs[0].feature_names or ())
        wanted = list(self.features.signals)
        have = list(source.feature_names)
        missing = [f for f in wanted if f not in have]
        if missing:
            raise EdgeValueError(
                f"the model's features need the signals {wanted}; the CAN mapping's features {have} lack {missing}. "
                "Name each signal in the mapping file's 'features'."
            )
        self._order = np.array([have.index(f) for f in wanted], dtype=int)
        self.signal_names = tuple(wanted)
        self._envelope = None
        self._envelope_cols = None
        if range_margin is not None:
            self._envelope = TrainedRange.from_spec(inputs[0], range_margin)
            self._envelope_cols = np.array([self.features.names.index(s) for s in wanted if s in self.features.names], dtype=int)
            self._envelope_src = np.array([wanted.index(self.features.names[c]) for c in self._envelope_cols], dtype=int)
        out_names = list(outputs[0].feature_names or ())
        if OUTPUT_NAME not in out_names:
            raise EdgeValueError(f"the model's outputs {out_names} must include {OUTPUT_NAME!r}")
        self._out_index = out_names.index(OUTPUT_NAME)
        missing_out = [n for n in (OUTPUT_NAME, VALID_OUTPUT) if n not in source.mapping.outputs]
        if missing_out:
            raise EdgeValueError(f"the CAN mapping's outputs lack {missing_out}; it has {list(source.mapping.outputs)}")
        if writer is not None and tuple(writer.fields) != SLOT_FIELDS:
            raise EdgeValueError(f"the estimate slot must have fields {list(SLOT_FIELDS)}, got {list(writer.fields)}")

        self._raw = np.empty(len(have), dtype=np.float32)
        self._x = np.empty((1, len(self.features.names)), dtype=np.float32)
        self._nan_features = np.full(len(self.features.names), np.nan, dtype=np.float32)
        self._held = math.nan
        self._good_run = 0
        self._valid = False
        self._was_ever_valid = False
        self._own_writer = own_writer
        self.stats = EstimatorStats()
        self.last: BrakeEstimate | None = None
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

    def __enter__(self) -> "BrakeEstimator":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- one cycle ---------------------------------------------------------------------------
    def step(self, tick: Any = None) -> BrakeEstimate:
        """One estimator cycle (see the module docstring). ``tick`` (a loop Tick) is not needed."""
        source = self._source
        if source is None:
            raise EdgeValueError("BrakeEstimator is closed; create a new one")
        self.stats.cycles += 1
        source.poll()
        now = self.clock.now()
        raw, stale_all = source.features(self._raw)
        signals = raw[self._order]
        stale = stale_all[self._order]
        oldest_age = now - min(source.value(name).t_s for name in self.signal_names)

        kind, reason = self._input_problem(signals, stale, source)
        features = self._nan_features
        pressure = math.nan
        if kind:
            self.features.reset()          # a gap: the windows start afresh on the next good sample
        else:
            features = self.features.push(signals)
            if not self.features.ready:
                kind = "warming up"
                reason = f"warming up: {self.features.count}/{self.features.layout.longest_window} samples in the windows"
        if not kind:
            self._x[0] = features
            try:
                y = self.model(self._x)
            except EdgeError as exc:  # a backend failure: this cycle has no estimate
                self.stats.model_errors += 1
                kind, reason = "model error", f"model error: {exc}"
            else:
                pressure = float(y[0, self._out_index])
                if not math.isfinite(pressure):
                    kind, reason = "model error", "model output not finite"
                else:
                    self.stats.estimates += 1
        if not kind:
            self._good_run += 1
            if not self._valid and self._good_run < self.recover_after:
                kind, reason = "recovering", f"recovering ({self._good_run}/{self.recover_after} good cycles)"
        else:
            self._good_run = 0

        if kind:
            return self._invalid(now, kind, reason, signals, stale, features, oldest_age)
        if not self._valid:
            if self._was_ever_valid:
                self.stats.recoveries += 1
                log.info("brake estimator: inputs good again, estimates valid (recovery %d)", self.stats.recoveries)
            self._valid = self._was_ever_valid = True
        self._held = pressure
        self._publish(pressure, True)
        if self._writer is not None:
            self._writer.write_values((pressure, 1.0), stamp_s=now - oldest_age)
        self.last = BrakeEstimate(now, pressure, True, "", signals.copy(), stale.copy(), features.copy(), oldest_age)
        return self.last

    def _input_problem(self, signals: np.ndarray, stale: np.ndarray, source: Any) -> tuple[str, str]:
        """(kind, message) of what makes this cycle's inputs unusable, ("", "") when they are fine."""
        if stale.any():
            names = [n for n, s in zip(self.signal_names, stale) if s]
            never = [n for n, v in zip(self.signal_names, signals) if not math.isfinite(float(v))]
            if never and len(never) == len(names):
                return "no frame yet", "no frame yet for " + ", ".join(never)
            return "stale input", "stale input " + ", ".join(names)
        if not np.isfinite(signals).all():
            return "non-finite input", "non-finite input " + ", ".join(
                n for n, v in zip(self.signal_names, signals) if not math.isfinite(float(v)))
        if getattr(source, "bus_off", False):
            return "bus-off", "CAN bus-off: " + str(getattr(source, "last_error", ""))
        if self._envelope is not None and len(self._envelope_cols):
            values = signals[self._envelope_src]
            lo, hi = self._envelope.low[self._envelope_cols], self._envelope.high[self._envelope_cols]
            bad = (values < lo) | (values > hi)
            if bad.any():
                names = [self.features.names[c] for c in self._envelope_cols[bad]]
                return "outside trained range", "outside the trained range: " + ", ".join(
                    f"{n} = {float(v):.4g} (trained {float(a):.4g}..{float(b):.4g})"
                    for n, v, a, b in zip(names, values[bad], lo[bad], hi[bad]))
        return "", ""

    def _invalid(self, now: float, kind: str, reason: str, signals: np.ndarray, stale: np.ndarray, features: np.ndarray,
                 oldest_age: float) -> BrakeEstimate:
        stats = self.stats
        stats.invalid_cycles += 1
        stats.reasons[kind] = stats.reasons.get(kind, 0) + 1
        if self._valid or stats.invalid_events == 0:
            stats.invalid_events += 1
            if self._valid:
                log.warning("brake estimator: estimates invalid: %s (last valid value held on CAN, flagged invalid)", reason)
        self._valid = False
        self.publish_invalid()
        self.last = BrakeEstimate(now, self._held, False, reason, signals.copy(), stale.copy(), features.copy(), oldest_age)
        return self.last

    def publish_invalid(self) -> None:
        """Put the held estimate on CAN flagged invalid and NaN into the slot (also the loop's safe action)."""
        if self._source is None:
            return
        self._publish(0.0 if math.isnan(self._held) else self._held, False)
        if self._writer is not None:
            self._writer.write_values((math.nan, 0.0))

    def _publish(self, pressure: float, valid: bool) -> None:
        ok = self._source.publish({OUTPUT_NAME: pressure, VALID_OUTPUT: 1.0 if valid else 0.0})
        if ok:
            self.stats.published += 1
        else:
            self.stats.publish_failures += 1

    # ---- running -----------------------------------------------------------------------------
    def run(self, *, duration_s: float | None = None, cycles: int | None = None, realtime: Any = None, step: Any = None):
        """Run at the model's rate in a :class:`~edge.control.loop.FixedRateLoop` on this app's clock
        until ``duration_s``/``cycles`` or a stop (Ctrl-C); returns the loop's stats. ``step``
        replaces :meth:`step` (a HIL rig wraps it to record the plant's truth alongside)."""
        from edge.control.loop import FixedRateLoop

        loop = FixedRateLoop(self.period_s, step or self.step, clock=self.clock, safe_action=self.publish_invalid,
                             realtime=realtime, name="brake-estimator")
        return loop.run(duration_s=duration_s, cycles=cycles)


def open_brake_estimator(
    bundle: Any,
    bus: Any,
    mapping: Any,
    *,
    db: Any = None,
    clock: Clock | None = None,
    backend: str = "auto",
    slot_name: str | None = None,
    with_slot: bool = True,
    stale_periods: float = 1.5,
    **kwargs: Any,
) -> BrakeEstimator:
    """Build the app from a bundle path (or a loaded model), a ``can.BusABC`` and a mapping (path or
    :class:`~edge.drivers.can_source.SignalMapping`; ``db`` defaults to the DBC the mapping names).
    Inputs go stale after ``stale_periods`` model periods. With ``with_slot`` a SlotWriter (named
    ``slot_name`` or a fresh name, ``app.writer.name``) is created and owned by the app."""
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

            writer = SlotWriter(SLOT_FIELDS, name=slot_name, clock=clock, label="brake_estimate")
        return BrakeEstimator(model, source, writer=writer, clock=clock, own_writer=True, **kwargs)
    except BaseException:
        source.close()
        if writer is not None:
            writer.close()
        raise


# --------------------------------------------------------------------------------------------------
# ``edge run ev-brake``
# --------------------------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bundle", nargs="?", default=DEFAULT_BUNDLE, help=f"the estimator bundle (default {DEFAULT_BUNDLE})")
    parser.add_argument("--sim", action="store_true", help="run against the HIL (hil_sim.rigs.ev_brake): EV on the dyno, virtual ECU, edge_sim CAN")
    parser.add_argument("--mapping", help="CAN mapping JSON (features, outputs, dbc); --sim uses the shipped ev_dyno mapping")
    parser.add_argument("--dbc", help="DBC file (default: the one the mapping names)")
    parser.add_argument("--interface", default="socketcan", help="python-can interface (default socketcan)")
    parser.add_argument("--channel", default="can0", help="CAN channel (default can0)")
    parser.add_argument("--backend", default="auto", help="auto | onnx | tflite (default auto: INT8 TFLite when available)")
    parser.add_argument("--duration", type=float, default=None, help="seconds to run (default: until Ctrl-C; --sim: 120 s)")
    parser.add_argument("--slot", default=None, help="shared-memory slot name for the estimate (default: a fresh name, printed)")
    parser.add_argument("--cycle-seed", type=int, default=None,
                        help="--sim: seed of the random drive cycle (default: the recipe's first held-out cycle)")
    parser.add_argument("--frame-loss", default=None, metavar="ONSET:DURATION[:P]",
                        help="--sim: drop EV_DRIVE frames from ONSET s for DURATION s with probability P (default 1)")
    parser.add_argument("--plot", default=None, help="--sim: write true vs estimated pressure to this PNG")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")


def run(args: argparse.Namespace) -> int:
    if args.sim:
        from hil_sim.rigs.ev_brake import run_from_args  # the HIL wiring lives in hil_sim, imported only for --sim

        return run_from_args(args)
    if not args.mapping:
        raise EdgeValueError("edge run ev-brake: --mapping is required on a device (the JSON that maps your DBC's signals to the model's features)")
    from edge.drivers.can_source import load_database, open_can_bus

    bus = open_can_bus(args.interface, args.channel)
    try:
        db = load_database(args.dbc) if args.dbc else None
        with open_brake_estimator(args.bundle, bus, args.mapping, db=db, backend=args.backend, slot_name=args.slot) as app:
            print(f"edge run ev-brake: {app.model.selection.backend} {app.model.selection.artifact} at {app.rate_hz:g} Hz; "
                  f"estimate slot {app.writer.name!r}", file=sys.stderr, flush=True)
            loop_stats = app.run(duration_s=args.duration)
            result = {"loop": str(loop_stats), "estimator": app.stats.as_dict()}
    finally:
        bus.shutdown()
    print(json.dumps(result, indent=2) if args.json else f"{result['loop']}\n{result['estimator']}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="edge run ev-brake", description="the EV's sensorless brake-pressure estimator")
    add_arguments(parser)
    return run(parser.parse_args(argv))
