"""The van's roll + sideslip estimator on the device: CAN in, the model at 50 Hz, CAN and a slot out.

:class:`VanEstimator` is handed its CAN source (a :class:`~edge.drivers.can_source.CanSource` over the
van's bus, DBC and mapping), its model (``edge.runtime.load`` of ``models/roll_sideslip.edgebundle``)
and its clock; :meth:`VanEstimator.run` drives :meth:`VanEstimator.step` from a
:class:`~edge.control.loop.FixedRateLoop` at the bundle's rate. Each cycle:

1. drain the bus (the ``VAN_IMU`` and ``VAN_CHASSIS`` frames update CanSource's latest-value table);
2. read the six features in the model's order (matched by name: the bundle's input feature names are
   the mapping's feature names) with their stale flags;
3. **valid inputs** — every feature received within ``stale_after_s`` (CanSource's per-signal limit;
   :func:`open_van_estimator` sets 2.5 model periods: one lost frame is bridged by the value held,
   a second is not), finite, and the speed inside ``speed_range_mps`` (the envelope the model was
   trained on; sideslip means nothing at walking pace): run the model, publish ``VAN_ESTIMATE``
   {RollAngle, SideslipAngle, EstimateValid = 1}, write the slot (``roll_rad``, ``sideslip_rad``,
   ``valid`` = 1) stamped with the oldest input's receive time, so a reader ages the measurement;
4. **otherwise the model is not run** (it never sees a stale or NaN input): ``VAN_ESTIMATE`` goes out
   with the last valid estimate *held* and ``EstimateValid = 0`` (the DBC's own flag: a receiver must
   ignore the values while it is 0), and the slot gets NaN values with ``valid`` = 0, so a
   :class:`~edge.control.failsafe.Failsafe` on the reader trips in the same cycle instead of waiting
   for the age limit. Estimates resume after ``recover_after`` consecutive good cycles.

The loop's safe action (it runs on every exit: stop, signal, exception) publishes one last invalid
frame and NaN slot value, so nothing downstream keeps using an estimate from a dead estimator.

**Hot reload.** Given a flash target directory (``edge flash --target DIR``) instead of a bundle, the
app watches ``DIR/current`` with a :class:`~edge.deploy.reload.ModelReloader`: a newly flashed model
is verified, loaded, interface-checked, warmed up and probe-tested on a background thread and takes
over at the start of a cycle; one that fails any check is refused and the running model stays.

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

import argparse
import json
import logging
import math
import os
import sys
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from edge.clock import Clock, MonotonicClock
from edge.errors import EdgeError, EdgeValueError

log = logging.getLogger("edge.apps.van")

#: The estimate's slot fields (SlotWriter), in order.
SLOT_FIELDS = ("roll_rad", "sideslip_rad", "valid")
#: The mapping's output names this app publishes.
OUTPUT_NAMES = ("roll_rad", "sideslip_rad")
VALID_OUTPUT = "estimate_valid"
DEFAULT_BUNDLE = os.path.join("models", "roll_sideslip.edgebundle")


@dataclass
class Estimate:
    """One cycle's result. ``roll_rad``/``sideslip_rad`` are the model's output when ``valid``, else
    the last valid estimate held (NaN before the first). ``features`` are the decoded inputs in the
    model's order (NaN before a signal's first frame), ``stale`` their stale flags, ``input_age_s``
    the oldest input's age, ``reason`` why the cycle is invalid ("" when valid)."""

    t_s: float
    roll_rad: float
    sideslip_rad: float
    valid: bool
    reason: str
    features: np.ndarray
    stale: np.ndarray
    input_age_s: float


@dataclass
class EstimatorStats:
    """Counters since construction: ``cycles``, ``estimates`` (model runs), ``invalid_cycles``,
    ``invalid_events`` (valid → invalid transitions, the first wait included), ``recoveries``
    (invalid → valid after having been valid), ``published`` / ``publish_failures`` (CAN sends),
    ``model_errors`` and the invalid cycles by reason."""

    cycles: int = 0
    estimates: int = 0
    invalid_cycles: int = 0
    invalid_events: int = 0
    recoveries: int = 0
    published: int = 0
    publish_failures: int = 0
    model_errors: int = 0
    model_swaps: int = 0
    reasons: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {k: (dict(v) if isinstance(v, dict) else v) for k, v in self.__dict__.items()}


class VanEstimator:
    """Roll + sideslip from CAN at the model's rate; see the module docstring for the cycle.

    ``model``: an ``edge.runtime`` model with one input whose ``feature_names`` the source's mapping
    provides and one output with ``roll_rad`` and ``sideslip_rad``. ``source``: a ``CanSource`` whose
    mapping has ``outputs`` for ``roll_rad``, ``sideslip_rad`` and ``estimate_valid``. ``writer``: an
    optional :class:`~edge.control.handoff.SlotWriter` with :data:`SLOT_FIELDS` (the app does not own
    it unless ``own_writer``). ``clock`` must be the source's clock. ``rate_hz`` defaults to the
    bundle's rate. ``speed_range_mps``: the envelope of valid estimates, on the ``vx_mps`` feature.
    ``reloader``: a :class:`~edge.deploy.reload.ModelReloader` whose model is ``model``; each cycle
    starts with its ``update()`` (never blocks), so a newly flashed model takes over between cycles.
    The app closes it on :meth:`close` when ``own_reloader``.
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
        speed_range_mps: tuple[float, float] = (5.0, 35.0),
        speed_feature: str = "vx_mps",
        own_writer: bool = False,
        reloader: Any = None,
        own_reloader: bool = False,
    ):
        self._source = None
        self._writer = None
        self._reloader = None
        self.model = model
        if reloader is not None and reloader.model is not model:
            raise EdgeValueError("VanEstimator: the reloader's current model must be the model passed in")
        self.clock = clock if clock is not None else getattr(source, "clock", None) or MonotonicClock()
        if getattr(source, "clock", self.clock) is not self.clock:
            raise EdgeValueError("VanEstimator: the clock must be the CanSource's clock (one time axis ages the inputs)")
        manifest = getattr(model, "manifest", None)
        rate = rate_hz if rate_hz is not None else (manifest.rate_hz if manifest is not None and manifest.rate_hz else None)
        if not rate or not (rate > 0 and math.isfinite(rate)):
            raise EdgeValueError(f"VanEstimator needs a rate: the bundle has none ({rate!r}); pass rate_hz")
        self.rate_hz = float(rate)
        self.period_s = 1.0 / self.rate_hz
        if recover_after < 1:
            raise EdgeValueError(f"recover_after must be >= 1 cycle, got {recover_after}")
        self.recover_after = int(recover_after)
        lo, hi = speed_range_mps
        if not lo < hi:
            raise EdgeValueError(f"speed_range_mps must be (low, high) with low < high, got {speed_range_mps}")
        self.speed_range_mps = (float(lo), float(hi))

        inputs, outputs = model.inputs, model.outputs
        if len(inputs) != 1 or len(outputs) != 1:
            raise EdgeValueError(f"VanEstimator expects a model with one input and one output, got {len(inputs)} and {len(outputs)}")
        wanted = list(inputs[0].feature_names or ())
        have = list(source.feature_names)
        missing = [f for f in wanted if f not in have]
        if not wanted or missing:
            raise EdgeValueError(
                f"the model's input features {wanted} must all be in the CAN mapping's features {have}; missing {missing}. "
                "Name each model feature in the mapping file's 'features'."
            )
        self._order = np.array([have.index(f) for f in wanted], dtype=int)
        self.feature_names = tuple(wanted)
        if speed_feature not in wanted:
            raise EdgeValueError(f"speed feature {speed_feature!r} is not a model input ({wanted})")
        self._speed_index = wanted.index(speed_feature)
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
        self._x = np.empty((1, len(wanted)), dtype=np.float32)
        self._held = (math.nan, math.nan)
        self._good_run = 0
        self._valid = False
        self._was_ever_valid = False
        self._own_writer = own_writer
        self.stats = EstimatorStats()
        self.last: Estimate | None = None
        self._source = source
        self._writer = writer
        self._reloader = reloader
        self._own_reloader = own_reloader

    # ---- lifecycle ---------------------------------------------------------------------------
    @property
    def source(self) -> Any:
        return self._source

    @property
    def writer(self) -> Any:
        return self._writer

    @property
    def reloader(self) -> Any:
        return self._reloader

    def close(self) -> None:
        """Close the source (the caller owns its bus) and, if owned, the writer and the reloader (which
        closes every model it holds). Safe to call twice."""
        source, self._source = self._source, None
        writer, self._writer = self._writer, None
        reloader, self._reloader = self._reloader, None
        try:
            if source is not None:
                source.close()
        finally:
            if writer is not None and self._own_writer:
                writer.close()
            if reloader is not None and self._own_reloader:
                reloader.close()

    def __enter__(self) -> "VanEstimator":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- one cycle ---------------------------------------------------------------------------
    def step(self, tick: Any = None) -> Estimate:
        """One estimator cycle (see the module docstring). ``tick`` (a loop Tick) is not needed."""
        source = self._source
        if source is None:
            raise EdgeValueError("VanEstimator is closed; create a new one")
        self.stats.cycles += 1
        if self._reloader is not None:
            model = self._reloader.update()  # a pointer swap when a checked candidate is ready, else nothing
            if model is not self.model:
                self.model = model
                self.stats.model_swaps += 1
                log.info("van estimator: now running %s", self._reloader.version)
        source.poll()
        now = self.clock.now()
        raw, stale_all = source.features(self._raw)
        x = self._x[0]
        x[:] = raw[self._order]
        stale = stale_all[self._order]
        oldest_age = now - min(source.value(name).t_s for name in self.feature_names)

        kind, reason = self._input_problem(x, stale, source)
        roll = sideslip = math.nan
        if not kind:
            try:
                y = self.model(self._x)
            except EdgeError as exc:  # a backend failure: this cycle has no estimate
                self.stats.model_errors += 1
                kind, reason = "model error", f"model error: {exc}"
            else:
                roll, sideslip = float(y[0, self._out_index[0]]), float(y[0, self._out_index[1]])
                if not (math.isfinite(roll) and math.isfinite(sideslip)):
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
            return self._invalid(now, kind, reason, x, stale, oldest_age)
        if not self._valid:
            if self._was_ever_valid:
                self.stats.recoveries += 1
                log.info("van estimator: inputs fresh again, estimates valid (recovery %d)", self.stats.recoveries)
            self._valid = self._was_ever_valid = True
        self._held = (roll, sideslip)
        self._publish(roll, sideslip, True)
        if self._writer is not None:
            self._writer.write_values((roll, sideslip, 1.0), stamp_s=now - oldest_age)
        self.last = Estimate(now, roll, sideslip, True, "", x.copy(), stale.copy(), oldest_age)
        return self.last

    def _input_problem(self, x: np.ndarray, stale: np.ndarray, source: Any) -> tuple[str, str]:
        """(kind, message) of what makes this cycle's inputs unusable, ("", "") when they are fine."""
        if stale.any():
            names = [n for n, s in zip(self.feature_names, stale) if s]
            never = [n for n, v in zip(self.feature_names, x) if not math.isfinite(float(v))]
            if never and len(never) == len(names):
                return "no frame yet", "no frame yet for " + ", ".join(never)
            return "stale input", "stale input " + ", ".join(names)
        if not np.isfinite(x).all():
            return "non-finite input", "non-finite input " + ", ".join(
                n for n, v in zip(self.feature_names, x) if not math.isfinite(float(v)))
        speed = float(x[self._speed_index])
        lo, hi = self.speed_range_mps
        if not lo <= speed <= hi:
            return "speed out of range", f"speed {speed:.2f} m/s outside the trained range {lo:g}..{hi:g} m/s"
        if getattr(source, "bus_off", False):
            return "bus-off", "CAN bus-off: " + str(getattr(source, "last_error", ""))
        return "", ""

    def _invalid(self, now: float, kind: str, reason: str, x: np.ndarray, stale: np.ndarray, oldest_age: float) -> Estimate:
        stats = self.stats
        stats.invalid_cycles += 1
        stats.reasons[kind] = stats.reasons.get(kind, 0) + 1
        if self._valid or stats.invalid_events == 0:
            stats.invalid_events += 1
            if self._valid:
                log.warning("van estimator: estimates invalid: %s (last valid values held on CAN, flagged invalid)", reason)
        self._valid = False
        self.publish_invalid()
        self.last = Estimate(now, self._held[0], self._held[1], False, reason, x.copy(), stale.copy(), oldest_age)
        return self.last

    def publish_invalid(self) -> None:
        """Put the held estimate on CAN flagged invalid and NaN into the slot (also the loop's safe action)."""
        if self._source is None:
            return
        roll, sideslip = self._held
        self._publish(0.0 if math.isnan(roll) else roll, 0.0 if math.isnan(sideslip) else sideslip, False)
        if self._writer is not None:
            self._writer.write_values((math.nan, math.nan, 0.0))

    def _publish(self, roll: float, sideslip: float, valid: bool) -> None:
        ok = self._source.publish({"roll_rad": roll, "sideslip_rad": sideslip, VALID_OUTPUT: 1.0 if valid else 0.0})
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
                             realtime=realtime, name="van-estimator")
        return loop.run(duration_s=duration_s, cycles=cycles)


def open_van_estimator(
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
    reload_options: dict[str, Any] | None = None,
    **kwargs: Any,
) -> VanEstimator:
    """Build the app from a bundle path, a flash target directory (hot reload, see the module
    docstring) or a loaded model, a ``can.BusABC`` and a mapping (path or
    :class:`~edge.drivers.can_source.SignalMapping`; ``db`` defaults to the DBC the mapping names).
    Inputs go stale after ``stale_periods`` model periods. With ``with_slot`` a SlotWriter (named
    ``slot_name`` or a fresh name, ``app.writer.name``) is created and owned by the app.
    ``reload_options`` go to the :class:`~edge.deploy.reload.ModelReloader` of a target directory."""
    from edge.drivers.can_source import SignalMapping, load_database, load_mapping

    clock = clock if clock is not None else MonotonicClock()
    if isinstance(mapping, (str, os.PathLike)):
        mapping = load_mapping(str(mapping))
    if not isinstance(mapping, SignalMapping):
        raise EdgeValueError(f"mapping: expected a path or a SignalMapping, got {type(mapping).__name__}")
    if db is None:
        if not mapping.dbc:
            raise EdgeValueError("the mapping names no 'dbc' file; pass db= (a cantools database) or add \"dbc\" to the mapping")
        db = load_database(mapping.dbc)
    reloader = None
    if isinstance(bundle, (str, os.PathLike)) and os.path.isdir(bundle):
        from edge.deploy.reload import ModelReloader

        reloader = ModelReloader(bundle, backend=backend, num_threads=1, clock=clock, **(reload_options or {}))
        model = reloader.model
    elif isinstance(bundle, (str, os.PathLike)):
        from edge.runtime import load

        model = load(bundle, backend=backend, num_threads=1)
    else:
        model = bundle
    try:
        return _open(model, bus, mapping, db, clock, slot_name, with_slot, stale_periods, reloader, kwargs)
    except BaseException:
        if reloader is not None:
            reloader.close()
        raise


def _open(model: Any, bus: Any, mapping: Any, db: Any, clock: Clock, slot_name: str | None, with_slot: bool,
          stale_periods: float, reloader: Any, kwargs: dict[str, Any]) -> VanEstimator:
    from edge.drivers.can_source import CanSource

    rate = kwargs.get("rate_hz") or (model.manifest.rate_hz if getattr(model, "manifest", None) is not None else None)
    if not rate:
        raise EdgeValueError("the bundle has no rate_hz; pass rate_hz=")
    source = CanSource(bus, db, mapping, clock=clock, stale_after_s=stale_periods / float(rate))
    writer = None
    try:
        if with_slot:
            from edge.control.handoff import SlotWriter

            writer = SlotWriter(SLOT_FIELDS, name=slot_name, clock=clock, label="van_estimate")
        return VanEstimator(model, source, writer=writer, clock=clock, own_writer=True, reloader=reloader,
                            own_reloader=reloader is not None, **kwargs)
    except BaseException:
        source.close()
        if writer is not None:
            writer.close()
        raise


# --------------------------------------------------------------------------------------------------
# ``edge run van``
# --------------------------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bundle", nargs="?", default=DEFAULT_BUNDLE,
                        help=f"the estimator bundle (default {DEFAULT_BUNDLE}), or a flash target directory: "
                             "then a newly flashed model takes over between cycles (hot reload)")
    parser.add_argument("--sim", action="store_true", help="run against the HIL (hil_sim.rigs.van): plant, virtual ECU, edge_sim CAN")
    parser.add_argument("--mapping", help="CAN mapping JSON (features, outputs, dbc); --sim uses the shipped van mapping")
    parser.add_argument("--dbc", help="DBC file (default: the one the mapping names)")
    parser.add_argument("--interface", default="socketcan", help="python-can interface (default socketcan)")
    parser.add_argument("--channel", default="can0", help="CAN channel (default can0)")
    parser.add_argument("--backend", default="auto", help="auto | onnx | tflite (default auto: INT8 TFLite when available)")
    parser.add_argument("--duration", type=float, default=None, help="seconds to run (default: until Ctrl-C; --sim: the manoeuvre)")
    parser.add_argument("--slot", default=None, help="shared-memory slot name for the estimate (default: a fresh name, printed)")
    parser.add_argument("--manoeuvre", default="sine_sweep_40kmh_mu0.85", help="--sim: the held-out manoeuvre to drive")
    parser.add_argument("--frame-loss", default=None, metavar="ONSET:DURATION[:P]",
                        help="--sim: drop VAN_IMU frames from ONSET s for DURATION s with probability P (default 1)")
    parser.add_argument("--plot", default=None, help="--sim: write true vs estimated roll and sideslip to this PNG")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")


def run(args: argparse.Namespace) -> int:
    if args.sim:
        from hil_sim.rigs.van import run_from_args  # the HIL wiring lives in hil_sim, imported only for --sim

        return run_from_args(args)
    if not args.mapping:
        raise EdgeValueError("edge run van: --mapping is required on a device (the JSON that maps your DBC's signals to the model's features)")
    from edge.drivers.can_source import load_database, open_can_bus

    bus = open_can_bus(args.interface, args.channel)
    try:
        db = load_database(args.dbc) if args.dbc else None
        with open_van_estimator(args.bundle, bus, args.mapping, db=db, backend=args.backend, slot_name=args.slot) as app:
            print(f"edge run van: {app.model.selection.backend} {app.model.selection.artifact} at {app.rate_hz:g} Hz; "
                  f"estimate slot {app.writer.name!r}"
                  + (f"; hot reload from {args.bundle} (running {app.reloader.version})" if app.reloader is not None else ""),
                  file=sys.stderr, flush=True)
            loop_stats = app.run(duration_s=args.duration)
            result = {"loop": str(loop_stats), "estimator": app.stats.as_dict()}
    finally:
        bus.shutdown()
    print(json.dumps(result, indent=2) if args.json else f"{result['loop']}\n{result['estimator']}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="edge run van", description="the van's roll + sideslip estimator")
    add_arguments(parser)
    return run(parser.parse_args(argv))
