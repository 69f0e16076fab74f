"""What every CAN estimator app shares: CAN in, a model at a fixed rate, CAN and a slot out.

The van's roll + sideslip estimator (:mod:`edge.apps.van_estimator`), the EV's brake-pressure
estimator (:mod:`edge.apps.brake_estimator`), the cascaded hybrid estimators
(:mod:`edge.apps.hybrid_estimator`, :mod:`edge.apps.tyre_load_estimator`) and the traction-loss
detector (:mod:`edge.apps.traction_detector`) are the same machine with different inputs and
outputs, so the machine lives here once; :class:`WindowedFeatureEstimator` adds the running-window
input row the van and the EV brake apps feed their models. :class:`CanEstimator` runs one cycle as

1. ``update()`` of the :class:`~edge.deploy.reload.ModelReloader`, if there is one: a newly flashed
   model takes over here, between cycles (a pointer swap; the loading happened off this thread);
2. drain the bus into the :class:`~edge.drivers.can_source.CanSource` latest-value table and read the
   app's signals (``signal_names``, matched by name against the mapping's features) with their
   stale flags;
3. **inputs unusable** — a signal not received within the source's ``stale_after_s``, a NaN, CAN
   bus-off, or what the app adds (:meth:`CanEstimator._check_inputs`: the van's speed envelope, the
   EV's trained signal range): the model is **not run**, the app is told (:meth:`_on_gap`);
4. otherwise the app builds the model input (:meth:`_model_input`; it may still say "warming up"),
   the model(s) run (:meth:`_infer`: by default ``output_names`` of the model's single output), and
   the values must be finite;
5. a valid cycle publishes the outputs (:meth:`_on_valid_cycle` may derive them, e.g. a debounced
   state) on CAN with ``estimate_valid = 1`` and writes the slot (outputs, the app's
   ``extra_slot_fields``, ``valid`` = 1) stamped with the oldest input's receive time, so a reader
   ages the measurement, not the computation; an invalid one holds the last valid outputs on CAN
   with ``estimate_valid = 0`` (a receiver must ignore them; :meth:`_invalid_outputs` may say
   otherwise, e.g. "UNKNOWN") and writes NaN with ``valid`` = 0 into the slot, so a
   :class:`~edge.control.failsafe.Failsafe` on the reader trips in the same cycle. Estimates resume
   after ``recover_after`` consecutive good cycles.

The loop's safe action (every exit: stop, signal, exception) publishes one last invalid frame and NaN
slot value. :func:`open_can_estimator` builds an app from a bundle path, a flash target directory
(hot reload) or a loaded model; the apps' command line is the ``edge`` command's face, :mod:`edge.cli.can_cmd`.

Example (a subclass: see the five apps)::

    app = open_can_estimator(VanEstimator, bundle, bus, "van.mapping.json"); app.run(duration_s=60)
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from edge.clock import Clock, MonotonicClock
from edge.errors import EdgeError, EdgeValueError
from edge.runtime.envelope import envelope_of

log = logging.getLogger("edge.apps")

#: The CAN mapping output every estimator publishes next to its values (the DBC's own validity flag).
VALID_OUTPUT = "estimate_valid"


@dataclass
class EstimatorStats:
    """Counters since construction: ``cycles``, ``estimates`` (model runs), ``invalid_cycles``,
    ``invalid_events`` (valid → invalid transitions, the first wait included), ``recoveries``
    (invalid → valid after having been valid), ``published`` / ``publish_failures`` (CAN sends),
    ``model_errors``, ``model_swaps`` (hot reloads), ``out_of_envelope`` (windows outside the training envelope,
    :mod:`edge.runtime.envelope`) and the invalid cycles by reason."""

    cycles: int = 0
    estimates: int = 0
    invalid_cycles: int = 0
    invalid_events: int = 0
    recoveries: int = 0
    published: int = 0
    publish_failures: int = 0
    model_errors: int = 0
    model_swaps: int = 0
    out_of_envelope: int = 0
    reasons: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {k: (dict(v) if isinstance(v, dict) else v) for k, v in self.__dict__.items()}


class CanEstimator:
    """The cycle of the module docstring. A subclass sets ``app_name``, ``output_names`` (the values it
    publishes: by default the model's outputs of those names, also the CAN mapping's outputs and the
    slot's fields before ``valid``) and implements :meth:`_model_input` and :meth:`_estimate`; it may
    add :meth:`_check_inputs` and :meth:`_on_gap`. An app whose published values are not the model's
    named outputs, or that keeps more than one model, overrides :meth:`_bind_outputs` and
    :meth:`_infer`; one with values of its own in the slot sets ``extra_slot_fields`` and
    :meth:`_slot_extras`; :meth:`_on_valid_cycle`, :meth:`_invalid_outputs`, :meth:`_can_message` and
    :meth:`_on_model_swap` are the other points an app may take over.

    ``model``: an ``edge.runtime`` model with one input and one output whose ``feature_names``
    include ``output_names``. ``source``: a ``CanSource`` whose mapping provides ``signal_names`` as
    features and ``output_names`` + ``estimate_valid`` as outputs. ``writer``: an optional
    :class:`~edge.control.handoff.SlotWriter` with :attr:`slot_fields` (owned if ``own_writer``).
    ``clock`` must be the source's clock. ``rate_hz`` defaults to the bundle's rate.
    ``reloader``: a :class:`~edge.deploy.reload.ModelReloader` whose model is ``model`` (owned if
    ``own_reloader``); it guarantees a swapped-in model has the same inputs and outputs.
    """

    app_name = "estimator"
    output_names: tuple[str, ...] = ()
    #: Slot fields between the outputs and ``valid``: values the app computes beside the estimate
    #: (this cycle's come from :meth:`_slot_extras`).
    extra_slot_fields: tuple[str, ...] = ()
    #: The estimate slot's fields: by default the outputs, the extras, then ``valid`` (1.0 or 0.0).
    slot_fields: tuple[str, ...] = ("valid",)
    #: The CAN mapping output that carries the validity flag.
    valid_output = VALID_OUTPUT
    #: The dtype the signals are decoded into (the model's features are computed from these values).
    signal_dtype: Any = np.float32

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if "slot_fields" not in cls.__dict__:  # an app may name its slot's fields itself
            cls.slot_fields = (*cls.output_names, *cls.extra_slot_fields, "valid")

    def __init__(self, model: Any, source: Any, signal_names: Sequence[str], *, writer: Any = None,
                 clock: Clock | None = None, rate_hz: float | None = None, recover_after: int = 1,
                 own_writer: bool = False, reloader: Any = None, own_reloader: bool = False):
        self._source = self._writer = self._reloader = None
        name = type(self).__name__
        self.model = model
        if reloader is not None and reloader.model is not model:
            raise EdgeValueError(f"{name}: the reloader's current model must be the model passed in")
        self.clock = clock if clock is not None else getattr(source, "clock", None) or MonotonicClock()
        if getattr(source, "clock", self.clock) is not self.clock:
            raise EdgeValueError(f"{name}: the clock must be the CanSource's clock (one time axis ages the inputs)")
        manifest = getattr(model, "manifest", None)
        rate = rate_hz if rate_hz is not None else (manifest.rate_hz if manifest is not None and manifest.rate_hz else None)
        if not rate or not (rate > 0 and math.isfinite(rate)):
            raise EdgeValueError(f"{name} needs a rate: the bundle has none ({rate!r}); pass rate_hz")
        self.rate_hz = float(rate)
        self.period_s = 1.0 / self.rate_hz
        if recover_after < 1:
            raise EdgeValueError(f"recover_after must be >= 1 cycle, got {recover_after}")
        self.recover_after = int(recover_after)

        inputs, outputs = model.inputs, model.outputs
        if len(inputs) != 1 or len(outputs) != 1:
            raise EdgeValueError(f"{name} expects a model with one input and one output, got {len(inputs)} and {len(outputs)}")
        wanted, have = list(signal_names), list(source.feature_names)
        missing = [f for f in wanted if f not in have]
        if not wanted or missing:
            raise EdgeValueError(
                f"the model's input features need the signals {wanted}; the CAN mapping's features {have} lack {missing}. "
                "Name each signal in the mapping file's 'features'."
            )
        self._order = np.array([have.index(f) for f in wanted], dtype=int)
        self.signal_names = tuple(wanted)
        self._bind_outputs(model)
        missing_can = [n for n in self.can_outputs if n not in source.mapping.outputs]
        if missing_can:
            raise EdgeValueError(f"the CAN mapping's outputs lack {missing_can}; it has {list(source.mapping.outputs)}")
        if writer is not None and tuple(writer.fields) != self.slot_fields:
            raise EdgeValueError(f"the estimate slot must have fields {list(self.slot_fields)}, got {list(writer.fields)}")

        self._raw = np.empty(len(have), dtype=self.signal_dtype)
        self._held: tuple[float, ...] = (math.nan,) * len(self.output_names)
        self._nan_outputs = (math.nan,) * len(self.output_names)
        self._nan_extras = (math.nan,) * len(self.extra_slot_fields)
        self._good_run = 0
        self._valid = False
        self._was_ever_valid = False
        self._own_writer = own_writer
        self._own_reloader = own_reloader
        self.stats = EstimatorStats()
        self.envelope = envelope_of(model)  # None for a bundle exported without one: no envelope check
        self.last: Any = None
        self._source, self._writer, self._reloader = source, writer, reloader

    @property
    def can_outputs(self) -> tuple[str, ...]:
        """The CAN mapping outputs this app publishes (the outputs and the validity flag)."""
        return (*self.output_names, self.valid_output)

    @property
    def published_values(self) -> tuple[float, ...]:
        """The output values last published as valid (held on CAN while invalid; NaN before the first)."""
        return self._held

    # ---- what a subclass provides --------------------------------------------------------------
    def _bind_outputs(self, model: Any) -> None:
        """Check the model's outputs and remember where the published values are in them (at construction)."""
        out_names = list(model.outputs[0].feature_names or ())
        missing_out = [n for n in self.output_names if n not in out_names]
        if missing_out:
            raise EdgeValueError(f"the model's outputs {out_names} must include {list(self.output_names)}")
        self._out_index = [out_names.index(n) for n in self.output_names]

    def _infer(self, x: Any) -> tuple[float, ...]:
        """The model(s)' values on the model input (checked finite, then :meth:`_on_valid_cycle` publishes them)."""
        y = self.model(x)
        return tuple(float(y[0, i]) for i in self._out_index)

    def _check_inputs(self, signals: np.ndarray, source: Any) -> tuple[str, str]:
        """An app's own reason the inputs are unusable (kind, message), ("", "") when none."""
        return "", ""

    def _model_input(self, signals: np.ndarray) -> tuple[str, str, Any]:
        """(kind, message, model input) from this cycle's good signals; a kind ("warming up"): no estimate."""
        raise NotImplementedError

    def _on_gap(self) -> None:
        """Called on every cycle whose inputs are unusable (e.g. to restart running windows)."""

    def _on_valid_cycle(self, values: tuple[float, ...], resumed: bool) -> tuple[float, ...]:
        """The values a valid cycle publishes, from the model's; ``resumed`` on the first valid cycle
        after invalid ones (or ever). Default: the model's values as they are."""
        return values

    def _invalid_outputs(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """(values on CAN, values in the slot's output fields) while the estimate is invalid: the last
        valid values held (0 before the first) flagged invalid on CAN, NaN in the slot."""
        return tuple(0.0 if math.isnan(v) else v for v in self._held), self._nan_outputs

    def _slot_extras(self) -> tuple[float, ...]:
        """This cycle's values of ``extra_slot_fields`` (written valid or not)."""
        return self._nan_extras

    def _can_message(self, values: tuple[float, ...], valid: bool) -> dict[str, float]:
        """The CAN mapping outputs of one publish."""
        message = dict(zip(self.output_names, values, strict=True))
        message[self.valid_output] = 1.0 if valid else 0.0
        return message

    def _on_model_swap(self) -> None:
        """Called when a hot-reloaded model has just taken over (``self.model`` is the new one)."""

    def _estimate(self, now: float, values: tuple[float, ...], valid: bool, reason: str, signals: np.ndarray,
                  stale: np.ndarray, input_age_s: float) -> Any:
        """The app's record of one cycle (``values``: the outputs, or the held ones when invalid)."""
        raise NotImplementedError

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

    def __enter__(self) -> "CanEstimator":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- one cycle ---------------------------------------------------------------------------
    def step(self, tick: Any = None) -> Any:
        """One cycle (see the module docstring). ``tick`` (a loop Tick) is not needed."""
        source = self._source
        if source is None:
            raise EdgeValueError(f"{type(self).__name__} is closed; create a new one")
        self.stats.cycles += 1
        if self._reloader is not None:
            model = self._reloader.update()  # a pointer swap when a checked candidate is ready, else nothing
            if model is not self.model:
                self.model = model
                self.stats.model_swaps += 1
                self.envelope = envelope_of(model)
                log.info("%s: now running %s", self.app_name, self._reloader.version)
                self._on_model_swap()
        source.poll()
        now = self.clock.now()
        raw, stale_all = source.features(self._raw)
        signals = raw[self._order]
        stale = stale_all[self._order]
        oldest_age = now - min(source.value(name).t_s for name in self.signal_names)

        kind, reason = self._input_problem(signals, stale, source)
        values: tuple[float, ...] = ()
        if kind:
            self._on_gap()
        else:
            kind, reason, x = self._model_input(signals)
        if not kind and self.envelope is not None and not self.envelope.inside(x):
            self.stats.out_of_envelope += 1  # the model is not run on a window unlike its training data
            kind, reason = "out of envelope", self.envelope.reason()
        if not kind:
            try:
                values = self._infer(x)
            except EdgeError as exc:  # a backend failure: this cycle has no estimate
                self.stats.model_errors += 1
                kind, reason = "model error", f"model error: {exc}"
            else:
                if not all(map(math.isfinite, values)):
                    self.stats.model_errors += 1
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
            return self._invalid(now, kind, reason, signals, stale, oldest_age)
        resumed = not self._valid
        if resumed:
            if self._was_ever_valid:
                self.stats.recoveries += 1
                log.info("%s: inputs good again, estimates valid (recovery %d)", self.app_name, self.stats.recoveries)
            self._valid = self._was_ever_valid = True
        values = self._held = self._on_valid_cycle(values, resumed)
        self._publish(values, True)
        if self._writer is not None:
            self._writer.write_values((*values, *self._slot_extras(), 1.0), stamp_s=now - oldest_age)
        self.last = self._estimate(now, values, True, "", signals, stale, oldest_age)
        return self.last

    def _input_problem(self, signals: np.ndarray, stale: np.ndarray, source: Any) -> tuple[str, str]:
        """(kind, message) of what makes this cycle's inputs unusable, ("", "") when they are fine."""
        if stale.any():
            names = [n for n, s in zip(self.signal_names, stale, strict=True) if s]
            never = [n for n, v in zip(self.signal_names, signals, strict=True) if not math.isfinite(float(v))]
            if never and len(never) == len(names):
                return "no frame yet", "no frame yet for " + ", ".join(never)
            return "stale input", "stale input " + ", ".join(names)
        if not np.isfinite(signals).all():
            return "non-finite input", "non-finite input " + ", ".join(
                n for n, v in zip(self.signal_names, signals, strict=True) if not math.isfinite(float(v)))
        if getattr(source, "bus_off", False):
            return "bus-off", "CAN bus-off: " + str(getattr(source, "last_error", ""))
        return self._check_inputs(signals, source)

    def _invalid(self, now: float, kind: str, reason: str, signals: np.ndarray, stale: np.ndarray, oldest_age: float) -> Any:
        stats = self.stats
        stats.invalid_cycles += 1
        stats.reasons[kind] = stats.reasons.get(kind, 0) + 1
        if self._valid or stats.invalid_events == 0:
            stats.invalid_events += 1
            if self._valid:
                log.warning("%s: estimates invalid: %s (last valid values held on CAN, flagged invalid)", self.app_name, reason)
        self._valid = False
        self._publish_invalid(self._slot_extras())
        self.last = self._estimate(now, self._held, False, reason, signals, stale, oldest_age)
        return self.last

    def publish_invalid(self) -> None:
        """Put the held estimate on CAN flagged invalid and NaN into the slot (also the loop's safe action)."""
        self._publish_invalid(self._nan_extras)

    def _publish_invalid(self, extras: tuple[float, ...]) -> None:
        if self._source is None:
            return
        on_can, in_slot = self._invalid_outputs()
        self._publish(on_can, False)
        if self._writer is not None:
            self._writer.write_values((*in_slot, *extras, 0.0))

    def _publish(self, values: tuple[float, ...], valid: bool) -> None:
        if self._source.publish(self._can_message(values, valid)):
            self.stats.published += 1
        else:
            self.stats.publish_failures += 1

    def summary(self) -> dict[str, Any]:
        """The app's figures for the command line's result (its counters, as a dict)."""
        return {"estimator": self.stats.as_dict()}

    # ---- running -----------------------------------------------------------------------------
    def run(self, *, duration_s: float | None = None, cycles: int | None = None, realtime: Any = None, step: Any = None):
        """Run at the model's rate in a :class:`~edge.control.loop.FixedRateLoop` on this app's clock
        until ``duration_s``/``cycles`` or a stop (Ctrl-C); returns the loop's stats. ``step``
        replaces :meth:`step` (a HIL rig wraps it to record the plant's truth alongside)."""
        from edge.control.loop import FixedRateLoop

        loop = FixedRateLoop(self.period_s, step or self.step, clock=self.clock, safe_action=self.publish_invalid,
                             realtime=realtime, name=self.app_name.replace(" ", "-"))
        return loop.run(duration_s=duration_s, cycles=cycles)


class WindowedFeatureEstimator(CanEstimator):
    """A :class:`CanEstimator` whose model input is one row of raw signals and their running
    statistics, named by the bundle: its input ``feature_names`` are a
    :mod:`edge.apps.brake_features` layout (``SIGNAL``, ``SIGNAL.mean[N]``, ``SIGNAL.std[N]``), which
    :class:`~edge.apps.brake_features.WindowFeatures` computes sample by sample exactly as the recipe
    did. The raw signals are the app's ``signal_names``. A gap in the inputs resets the windows (a
    window of consecutive samples cannot span it) and the cycles say "warming up" until the longest
    window is full again. A layout of raw signals only (no windows) is ready on its first sample.

    The windows count samples, so ``rate_hz`` must be the bundle's when the layout has windows.
    ``_estimate`` takes this cycle's feature row with :meth:`_take_features` (NaN when the model had
    none this cycle).
    """

    def __init__(self, model: Any, source: Any, **options: Any):
        from edge.apps.brake_features import WindowFeatures

        spec = model.inputs[0] if len(model.inputs) == 1 else None
        names = list(spec.feature_names or ()) if spec is not None else []
        if spec is not None and not names:
            raise EdgeValueError(f"{type(self).__name__}: the model's input has no feature_names (the bundle must name "
                                 "the signals and windows it was trained on)")
        self.features = WindowFeatures.from_names(names) if names else None
        derived = self._derived_signals(model)  # computed by the app, not read off the bus
        super().__init__(model, source, [s for s in self.features.signals if s not in derived] if names else [], **options)
        manifest = getattr(model, "manifest", None)
        if (self.features.layout.longest_window > 1 and manifest is not None and manifest.rate_hz
                and abs(self.rate_hz - manifest.rate_hz) > 1e-9):
            raise EdgeValueError(f"rate_hz {self.rate_hz} differs from the bundle's {manifest.rate_hz} Hz: the running windows "
                                 "count samples at the rate the model was trained at")
        self._x = np.empty((1, len(self.features.names)), dtype=np.float32)
        self._nan_features = np.full(len(self.features.names), np.nan, dtype=np.float32)
        self._features_now = self._nan_features

    def _derived_signals(self, model: Any) -> tuple[str, ...]:  # the layout's last signals, computed by the app
        return ()

    def _with_derived(self, signals: np.ndarray) -> np.ndarray:  # the bus's signals and the derived ones appended
        return signals

    def _on_gap(self) -> None:
        self.features.reset()  # a window of consecutive samples cannot span a gap: start afresh
        self._features_now = self._nan_features

    def _model_input(self, signals: np.ndarray) -> tuple[str, str, Any]:
        features = self._features_now = self.features.push(self._with_derived(signals))
        if not self.features.ready:
            return ("warming up", f"warming up: {self.features.count}/{self.features.layout.longest_window} samples in the windows",
                    None)
        self._x[0] = features
        return "", "", self._x

    def _take_features(self) -> np.ndarray:
        """A copy of this cycle's feature row (NaN when none was computed), for the cycle's record."""
        features, self._features_now = self._features_now, self._nan_features
        return features.copy()


def open_can_estimator(app_class: type, bundle: Any, bus: Any, mapping: Any, *, db: Any = None, clock: Clock | None = None,
                       backend: str = "auto", slot_name: str | None = None, with_slot: bool = True,
                       stale_periods: float = 2.5, slot_label: str = "estimate",
                       reload_options: dict[str, Any] | None = None, **kwargs: Any) -> Any:
    """Build ``app_class`` (a :class:`CanEstimator`) from a bundle path, a flash target directory (hot
    reload: a :class:`~edge.deploy.reload.ModelReloader` with ``reload_options`` watches it) or a
    loaded model, a ``can.BusABC`` and a mapping (path or
    :class:`~edge.drivers.can_source.SignalMapping`; ``db`` defaults to the DBC the mapping names).
    Inputs go stale after ``stale_periods`` model periods. With ``with_slot`` a SlotWriter (named
    ``slot_name`` or a fresh name, ``app.writer.name``) is created and owned by the app.
    ``kwargs`` go to the app's constructor."""
    from edge.drivers.can_check import start_up_check
    from edge.drivers.can_source import CanSource, SignalMapping, load_database, load_mapping

    clock = clock if clock is not None else MonotonicClock()
    if isinstance(mapping, (str, os.PathLike)):
        mapping = load_mapping(str(mapping))
    if not isinstance(mapping, SignalMapping):
        raise EdgeValueError(f"mapping: expected a path or a SignalMapping, got {type(mapping).__name__}")
    if db is None:
        if not mapping.dbc:
            raise EdgeValueError("the mapping names no 'dbc' file; pass db= (a cantools database) or add \"dbc\" to the mapping")
        db = load_database(mapping.dbc, strict=mapping.strict)
    from edge.deploy.reload import open_model

    model, reloader = open_model(bundle, backend=backend, clock=clock, **(reload_options or {}))
    source = writer = None
    try:
        rate = kwargs.get("rate_hz") or (model.manifest.rate_hz if getattr(model, "manifest", None) is not None else None)
        if not rate:
            raise EdgeValueError("the bundle has no rate_hz; pass rate_hz=")
        stale_after_s = mapping.stale_after_s or stale_periods / float(rate)
        units = start_up_check(mapping, db, model, float(rate), stale_after_s)
        source = CanSource(bus, db, mapping, clock=clock, stale_after_s=stale_after_s, units=units)
        if with_slot:
            from edge.control.handoff import SlotWriter

            writer = SlotWriter(app_class.slot_fields, name=slot_name, clock=clock, label=slot_label)
        return app_class(model, source, writer=writer, clock=clock, own_writer=True, reloader=reloader,
                         own_reloader=reloader is not None, **kwargs)
    except BaseException:
        for closer in (source, writer, reloader):
            if closer is not None:
                closer.close()
        raise
