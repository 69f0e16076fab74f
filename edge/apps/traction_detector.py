"""The Formula-Student traction-loss detector on the device: CAN in at 20 Hz, a GRU over the last second,
a debounced traction state out on CAN and in a slot.

:class:`TractionDetector` is handed its CAN source (a :class:`~edge.drivers.can_source.CanSource` over
the car's bus with ``formula_student.mapping.json``), its model(s) and its clock; :meth:`run` drives
:meth:`step` from a :class:`~edge.control.loop.FixedRateLoop` at the bundle's 20 Hz. Each cycle:

1. drain the bus; read the 12 raw channels (:data:`~edge.apps.traction_features.RAW_CHANNELS`) with
   their stale flags;
2. **a good sample** (every channel received within ``stale_after_s``, finite, not bus-off) goes
   through :class:`~edge.apps.traction_features.TractionFeatures` (the training set's own code) into a
   preallocated ring of 20 rows; **a bad sample** empties the ring and restarts the features (their
   rate-of-change terms would otherwise span the gap);
3. **a full window** (20 consecutive good samples, 1 s) runs the model: the single-stage GRU's
   softmax over GRIP + five events, or the two-stage pair — P(EVENT) from stage 1, which event from
   stage 2, P(GRIP) = 1 − P(EVENT), P(event k) = P(EVENT)·P₂(k) — and the live state machine
   (:class:`TractionStateMachine`) updates;
4. **otherwise** (window not full, bad sample, model failure) no detection is claimed: the state is
   ``UNKNOWN`` (0), ``StateValid`` = 0, probabilities 0 on CAN and NaN in the slot, and the state
   machine starts afresh once the window is full again.

Out every cycle: ``FS_TRACTION_STATE`` {State, StateValid, ProbGrip … ProbUndersteer, AliveCounter}
and the slot (:data:`SLOT_FIELDS`). The loop's safe action (every exit) publishes ``UNKNOWN``, invalid.

The state machine is the seed's "temporal hysteresis" (seed 001 §3.5): an event starts after
``enter_cycles`` consecutive windows whose P(event) ≥ ``enter_threshold`` (the two-stage model's
tuned stage-1 threshold, or 0.5), and ends after ``exit_cycles`` consecutive windows with P(event) <
``exit_threshold`` (lower than the entry's, so one noisy window does not flicker the state); a
different event type must likewise win ``enter_cycles`` windows in a row to replace the current one.

Wiring (Pi + MCP2515 HAT on the car's CAN): see :mod:`edge.drivers.can_source`; the car's ECU sends
``FS_WHEEL_SPEEDS`` (0x200), ``FS_IMU_ACCEL`` (0x201), ``FS_IMU_GYRO`` (0x202) every 10 ms and
``FS_POWERTRAIN`` (0x203) every 20 ms; the detector answers ``FS_TRACTION_STATE`` (0x210) every 50 ms.
``edge run traction --sim`` runs the same code against the HIL (``hil_sim.rigs.traction``).

Example::

    bus = open_can_bus("socketcan", "can0")
    app = open_traction_detector("models/traction_stage1.edgebundle", bus, "formula_student.mapping.json")
    app.run(duration_s=60)          # 20 Hz; app.last.state_name, app.stats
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

from edge.apps.traction_features import CLASSES, EVENT_CLASSES, N_FEATURES, RAW_CHANNELS, TractionFeatures
from edge.clock import Clock, MonotonicClock
from edge.errors import EdgeError, EdgeValueError

log = logging.getLogger("edge.apps.traction")

#: State codes on CAN and in the slot: 0 UNKNOWN (no valid window), then CLASSES in order.
STATES = ("UNKNOWN",) + CLASSES
UNKNOWN, GRIP = 0, 1
#: Probability outputs (mapping names), in CLASSES order.
PROB_OUTPUTS = tuple(f"p_{c.lower()}" for c in CLASSES)
STATE_OUTPUT, VALID_OUTPUT, COUNTER_OUTPUT = "traction_state", "state_valid", "alive_counter"
#: The slot's fields, in order.
SLOT_FIELDS = ("state",) + PROB_OUTPUTS + ("valid",)
DEFAULT_BUNDLE = os.path.join("models", "traction_stage1.edgebundle")
WINDOW = 20


class TractionStateMachine:
    """Debounced traction state from per-window probabilities (see the module docstring).

    ``update(p_classes)`` takes P over :data:`CLASSES` (GRIP first) and returns the state code
    (1 GRIP, 2… the events; never UNKNOWN). ``reset()`` forgets everything (back to GRIP).

    Example::

        sm = TractionStateMachine(enter_threshold=0.5, exit_threshold=0.3, enter_cycles=2, exit_cycles=3)
        state = sm.update(probabilities)
    """

    def __init__(self, enter_threshold: float = 0.5, exit_threshold: float | None = None, enter_cycles: int = 2,
                 exit_cycles: int = 3):
        exit_threshold = 0.6 * enter_threshold if exit_threshold is None else exit_threshold
        if not 0.0 < exit_threshold <= enter_threshold < 1.0:
            raise EdgeValueError(f"thresholds must satisfy 0 < exit <= enter < 1, got enter {enter_threshold}, "
                                 f"exit {exit_threshold}")
        if enter_cycles < 1 or exit_cycles < 1:
            raise EdgeValueError(f"enter_cycles and exit_cycles must be >= 1, got {enter_cycles}, {exit_cycles}")
        self.enter_threshold = float(enter_threshold)
        self.exit_threshold = float(exit_threshold)
        self.enter_cycles = int(enter_cycles)
        self.exit_cycles = int(exit_cycles)
        self.reset()

    def reset(self) -> None:
        self.state = GRIP
        self._candidate = GRIP
        self._candidate_run = 0
        self._calm_run = 0

    def update(self, p_classes: np.ndarray) -> int:
        p_event = 1.0 - float(p_classes[0])
        event = GRIP + 1 + int(np.argmax(p_classes[1:]))     # the most likely event's state code
        if self.state == GRIP:
            if p_event >= self.enter_threshold:
                self._candidate_run = self._candidate_run + 1 if event == self._candidate else 1
                self._candidate = event
                if self._candidate_run >= self.enter_cycles:
                    self.state, self._calm_run = event, 0
            else:
                self._candidate, self._candidate_run = GRIP, 0
            return self.state
        # in an event
        if p_event < self.exit_threshold:
            self._calm_run += 1
            if self._calm_run >= self.exit_cycles:
                self.state, self._candidate, self._candidate_run = GRIP, GRIP, 0
            return self.state
        self._calm_run = 0
        if p_event >= self.enter_threshold and event != self.state:
            self._candidate_run = self._candidate_run + 1 if event == self._candidate else 1
            self._candidate = event
            if self._candidate_run >= self.enter_cycles:
                self.state = event
        else:
            self._candidate, self._candidate_run = self.state, 0
        return self.state


@dataclass
class Detection:
    """One cycle's result. ``state`` a code of :data:`STATES` (0 UNKNOWN when not ``valid``),
    ``probabilities`` over CLASSES (NaN when the model did not run), ``raw_class`` the model's own
    per-window decision (-1 when not run), ``window_fill`` good samples in the ring (0–20),
    ``reason`` why the cycle is invalid ("" when valid), ``raw`` the cycle's decoded raw channels
    (:data:`~edge.apps.traction_features.RAW_CHANNELS` order; NaN before a signal's first frame)."""

    t_s: float
    state: int
    valid: bool
    probabilities: np.ndarray
    raw_class: int
    window_fill: int
    reason: str
    raw: np.ndarray

    @property
    def state_name(self) -> str:
        return STATES[self.state]


@dataclass
class DetectorStats:
    """Counters since construction: ``cycles``, ``inferences`` (model runs), ``invalid_cycles``,
    ``window_resets`` (bad samples that emptied the ring), ``events_started`` (state machine GRIP →
    event), ``published`` / ``publish_failures``, ``model_errors`` and invalid cycles by reason."""

    cycles: int = 0
    inferences: int = 0
    invalid_cycles: int = 0
    window_resets: int = 0
    events_started: int = 0
    published: int = 0
    publish_failures: int = 0
    model_errors: int = 0
    reasons: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {k: (dict(v) if isinstance(v, dict) else v) for k, v in self.__dict__.items()}


def _class_labels(model: Any) -> tuple[str, ...]:
    outputs = model.outputs
    if len(model.inputs) != 1 or len(outputs) != 1:
        raise EdgeValueError(f"a traction model has one input and one output, got {len(model.inputs)} and {len(outputs)}")
    return tuple(outputs[0].class_labels or ())


def two_stage_threshold(model: Any) -> float | None:
    """The tuned stage-1 threshold stored in a stage-1 bundle's manifest, None if it has none."""
    manifest = getattr(model, "manifest", None)
    raw = getattr(manifest, "raw", None) or {}
    value = raw.get("training", {}).get("two_stage", {}).get("threshold")
    return float(value) if value is not None else None


class TractionDetector:
    """Traction state from CAN at the model's rate; see the module docstring for the cycle.

    ``model``: an ``edge.runtime`` model over a (1, 20, 29) window of
    :data:`~edge.apps.traction_features.FEATURES` — the single-stage GRU (classes = CLASSES) or, with
    ``stage2``, stage 1 (classes GRIP, EVENT) and stage 2 (classes EVENT_CLASSES). ``threshold``:
    stage 1's P(EVENT) threshold (default: the bundle's tuned one); it is also the state machine's
    entry threshold unless ``enter_threshold`` is given. ``source``: a CanSource whose mapping has the
    raw channels as features and the FS_TRACTION_STATE outputs. ``writer``: an optional SlotWriter
    with :data:`SLOT_FIELDS`. ``clock`` must be the source's clock.
    """

    def __init__(
        self,
        model: Any,
        source: Any,
        *,
        stage2: Any = None,
        threshold: float | None = None,
        enter_threshold: float | None = None,
        exit_threshold: float | None = None,
        enter_cycles: int = 2,
        exit_cycles: int = 3,
        writer: Any = None,
        clock: Clock | None = None,
        rate_hz: float | None = None,
        own_writer: bool = False,
        own_models: Sequence[Any] = (),
    ):
        self._source = None
        self._writer = None
        self.model = model
        self.stage2 = stage2
        self.clock = clock if clock is not None else getattr(source, "clock", None) or MonotonicClock()
        if getattr(source, "clock", self.clock) is not self.clock:
            raise EdgeValueError("TractionDetector: the clock must be the CanSource's clock (one time axis ages the inputs)")
        manifest = getattr(model, "manifest", None)
        rate = rate_hz if rate_hz is not None else (manifest.rate_hz if manifest is not None and manifest.rate_hz else None)
        if not rate or not (rate > 0 and math.isfinite(rate)):
            raise EdgeValueError(f"TractionDetector needs a rate: the bundle has none ({rate!r}); pass rate_hz")
        self.rate_hz = float(rate)
        self.period_s = 1.0 / self.rate_hz

        # the model(s): shapes and classes
        spec = model.inputs[0]
        if tuple(spec.shape) != (1, WINDOW, N_FEATURES):
            raise EdgeValueError(f"the traction model's input must be (1, {WINDOW}, {N_FEATURES}), got {list(spec.shape)}")
        labels = _class_labels(model)
        if stage2 is None:
            if labels != CLASSES:
                hint = " (a stage-1 bundle: pass its stage 2)" if labels == ("GRIP", "EVENT") else ""
                raise EdgeValueError(f"a single-stage traction model must have classes {list(CLASSES)}, got {list(labels)}{hint}")
            self.two_stage = False
            self.threshold = None
        else:
            if labels != ("GRIP", "EVENT"):
                raise EdgeValueError(f"stage 1 must have classes ['GRIP', 'EVENT'], got {list(labels)}")
            if _class_labels(stage2) != EVENT_CLASSES:
                raise EdgeValueError(f"stage 2 must have classes {list(EVENT_CLASSES)}, got {list(_class_labels(stage2))}")
            if tuple(stage2.inputs[0].shape) != (1, WINDOW, N_FEATURES):
                raise EdgeValueError(f"stage 2's input must be (1, {WINDOW}, {N_FEATURES}), got {list(stage2.inputs[0].shape)}")
            t = threshold if threshold is not None else two_stage_threshold(model)
            if t is None:
                raise EdgeValueError("the stage-1 bundle carries no tuned threshold (training.two_stage.threshold); pass threshold=")
            if not 0.0 < t < 1.0:
                raise EdgeValueError(f"threshold must be in (0, 1), got {t}")
            self.two_stage = True
            self.threshold = float(t)
        enter = enter_threshold if enter_threshold is not None else (self.threshold or 0.5)
        self.state_machine = TractionStateMachine(enter, exit_threshold, enter_cycles, exit_cycles)

        # the CAN side
        have = list(source.feature_names)
        missing = [c for c in RAW_CHANNELS if c not in have]
        if missing:
            raise EdgeValueError(f"the CAN mapping's features {have} lack the detector's raw channels {missing}; "
                                 "name each in the mapping file's 'features'")
        self._order = np.array([have.index(c) for c in RAW_CHANNELS], dtype=int)
        outs = (STATE_OUTPUT, VALID_OUTPUT, COUNTER_OUTPUT) + PROB_OUTPUTS
        missing_out = [n for n in outs if n not in source.mapping.outputs]
        if missing_out:
            raise EdgeValueError(f"the CAN mapping's outputs lack {missing_out}; it has {list(source.mapping.outputs)}")
        if writer is not None and tuple(writer.fields) != SLOT_FIELDS:
            raise EdgeValueError(f"the traction slot must have fields {list(SLOT_FIELDS)}, got {list(writer.fields)}")

        # Preallocated per-cycle state. The ring holds every feature row twice (at k and k + 20), so
        # the window ending at any slot is one contiguous (1, 20, 29) view; the 20 views are made once.
        self._all_raw = np.empty(len(have), dtype=np.float64)
        self._raw = np.empty(len(RAW_CHANNELS), dtype=np.float64)
        self._stale = np.empty(len(RAW_CHANNELS), dtype=bool)
        self._ring = np.zeros((2 * WINDOW, N_FEATURES), dtype=np.float32)
        self._views = [self._ring[k + 1:k + 1 + WINDOW][None] for k in range(WINDOW)]
        self._head = WINDOW - 1     # slot of the newest row
        self._fill = 0
        self._features = TractionFeatures()
        self._probs = np.empty(len(CLASSES), dtype=np.float64)
        self._p_stage1 = np.empty(2, dtype=np.float64)
        self._nan_probs = np.full(len(CLASSES), np.nan)
        self._slot_values = np.zeros(len(SLOT_FIELDS), dtype=np.float64)
        self._out: dict[str, float] = {n: 0.0 for n in outs}
        self._counter = 0
        self._was_valid = False
        self._own_writer = own_writer
        self._own_models = tuple(own_models)
        self.stats = DetectorStats()
        self.last: Detection | None = None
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
        """Close the source (the caller owns its bus) and, if owned, the writer and the models in
        ``own_models``. Safe to call twice."""
        source, self._source = self._source, None
        writer, self._writer = self._writer, None
        if source is not None:
            source.close()
        if writer is not None and self._own_writer:
            writer.close()
        models, self._own_models = self._own_models, ()
        for m in models:
            m.close()

    def __enter__(self) -> "TractionDetector":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- one cycle ---------------------------------------------------------------------------
    def step(self, tick: Any = None) -> Detection:
        """One detector cycle (see the module docstring). ``tick`` (a loop Tick) is not needed."""
        source = self._source
        if source is None:
            raise EdgeValueError("TractionDetector is closed; create a new one")
        self.stats.cycles += 1
        source.poll()
        now = self.clock.now()
        all_raw, stale_all = source.features(self._all_raw)
        raw = self._raw
        np.take(all_raw, self._order, out=raw)
        np.take(stale_all, self._order, out=self._stale)
        kind, reason = self._sample_problem(raw, self._stale, source)
        if kind:
            if self._fill or self.stats.window_resets == 0:
                self.stats.window_resets += 1
            self._fill = 0
            self._features.reset()
            return self._invalid(now, kind, reason)
        row = self._features.update(raw)
        self._head = (self._head + 1) % WINDOW
        self._ring[self._head] = row
        self._ring[self._head + WINDOW] = row
        self._fill = min(self._fill + 1, WINDOW)
        if self._fill < WINDOW:
            return self._invalid(now, "filling window", f"window filling ({self._fill}/{WINDOW} samples)")
        window = self._views[self._head]
        try:
            raw_class = self._infer(window)
        except EdgeError as exc:     # a backend failure: this cycle claims nothing
            self.stats.model_errors += 1
            return self._invalid(now, "model error", f"model error: {exc}")
        if not np.isfinite(self._probs).all():
            self.stats.model_errors += 1
            return self._invalid(now, "model error", "model output not finite")
        self.stats.inferences += 1
        if not self._was_valid:
            self.state_machine.reset()
            self._was_valid = True
        before = self.state_machine.state
        state = self.state_machine.update(self._probs)
        if before == GRIP and state != GRIP:
            self.stats.events_started += 1
            log.info("traction: %s (P(event) %.2f)", STATES[state], 1.0 - self._probs[0])
        self._publish(state, True, self._probs)
        if self._writer is not None:
            v = self._slot_values
            v[0] = state
            v[1:1 + len(CLASSES)] = self._probs
            v[-1] = 1.0
            self._writer.write_values(v, stamp_s=now)
        self.last = Detection(now, state, True, self._probs.copy(), raw_class, self._fill, "", self._raw.copy())
        return self.last

    def _infer(self, window: np.ndarray) -> int:
        """Fill ``self._probs`` (over CLASSES) from the window; return the model's own class decision."""
        p = self._probs
        if not self.two_stage:
            _softmax_into(self.model(window).reshape(-1), p)
            return int(np.argmax(p))
        p1 = self._p_stage1
        _softmax_into(self.model(window).reshape(-1), p1)
        _softmax_into(self.stage2(window).reshape(-1), p[1:])     # stage 2's softmax lands in p[1:]
        p_event = float(p1[1])
        p[1:] *= p_event
        p[0] = 1.0 - p_event
        return 1 + int(np.argmax(p[1:])) if p_event >= self.threshold else 0

    def _sample_problem(self, raw: np.ndarray, stale: np.ndarray, source: Any) -> tuple[str, str]:
        if stale.any():
            names = [n for n, s in zip(RAW_CHANNELS, stale) if s]
            never = [n for n, v in zip(RAW_CHANNELS, raw) if not math.isfinite(float(v))]
            if never and len(never) == len(names):
                return "no frame yet", "no frame yet for " + ", ".join(never)
            return "stale input", "stale input " + ", ".join(names)
        if not np.isfinite(raw).all():
            return "non-finite input", "non-finite input " + ", ".join(
                n for n, v in zip(RAW_CHANNELS, raw) if not math.isfinite(float(v)))
        if getattr(source, "bus_off", False):
            return "bus-off", "CAN bus-off: " + str(getattr(source, "last_error", ""))
        return "", ""

    def _invalid(self, now: float, kind: str, reason: str) -> Detection:
        stats = self.stats
        stats.invalid_cycles += 1
        stats.reasons[kind] = stats.reasons.get(kind, 0) + 1
        if self._was_valid:
            log.warning("traction: detection invalid: %s (state UNKNOWN, flagged invalid)", reason)
        self._was_valid = False
        self.publish_invalid()
        self.last = Detection(now, UNKNOWN, False, self._nan_probs.copy(), -1, self._fill, reason, self._raw.copy())
        return self.last

    def publish_invalid(self) -> None:
        """State UNKNOWN, invalid, probabilities 0 on CAN; NaN probabilities in the slot (also the
        loop's safe action)."""
        if self._source is None:
            return
        self._publish(UNKNOWN, False, None)
        if self._writer is not None:
            v = self._slot_values
            v[:] = np.nan
            v[0] = UNKNOWN
            v[-1] = 0.0
            self._writer.write_values(v)

    def _publish(self, state: int, valid: bool, probs: np.ndarray | None) -> None:
        out = self._out
        out[STATE_OUTPUT] = float(state)
        out[VALID_OUTPUT] = 1.0 if valid else 0.0
        for k, name in enumerate(PROB_OUTPUTS):
            out[name] = float(probs[k]) if probs is not None else 0.0
        out[COUNTER_OUTPUT] = float(self._counter)
        self._counter = (self._counter + 1) % 16
        if self._source.publish(out):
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
                             realtime=realtime, name="traction-detector")
        return loop.run(duration_s=duration_s, cycles=cycles)


def _softmax_into(logits: np.ndarray, out: np.ndarray) -> None:
    np.subtract(logits, logits.max(), out=out)
    np.exp(out, out=out)
    out /= out.sum()


def load_traction_models(bundle: Any, *, stage2: Any = None, backend: str = "auto") -> tuple[Any, Any, tuple]:
    """(model, stage2 or None, the models this call loaded — the caller closes those) from a bundle
    path or a loaded model. A stage-1 bundle names its stage 2 (``training.two_stage.stage2_bundle``);
    it is loaded from beside it unless ``stage2`` (a path or a loaded model) is given."""
    from edge.runtime import load

    loaded: list[Any] = []
    model = bundle
    if isinstance(bundle, (str, os.PathLike)):
        model = load(bundle, backend=backend, num_threads=1)
        loaded.append(model)
    try:
        if stage2 is None and _class_labels(model) == ("GRIP", "EVENT"):
            raw = getattr(model.manifest, "raw", {}) or {}
            name = raw.get("training", {}).get("two_stage", {}).get("stage2_bundle")
            if not name or not isinstance(bundle, (str, os.PathLike)):
                raise EdgeValueError("a stage-1 traction model needs its stage 2: pass stage2= (a bundle path or a loaded model)")
            stage2 = os.path.join(os.path.dirname(os.path.abspath(bundle)), name)
        if isinstance(stage2, (str, os.PathLike)):
            stage2 = load(stage2, backend=backend, num_threads=1)
            loaded.append(stage2)
    except BaseException:
        for m in loaded:
            m.close()
        raise
    return model, stage2, tuple(loaded)


def open_traction_detector(
    bundle: Any,
    bus: Any,
    mapping: Any,
    *,
    stage2: Any = None,
    db: Any = None,
    clock: Clock | None = None,
    backend: str = "auto",
    slot_name: str | None = None,
    with_slot: bool = True,
    stale_periods: float = 2.5,
    **kwargs: Any,
) -> TractionDetector:
    """Build the app from a bundle (path or loaded model; a stage-1 bundle brings its stage 2), a
    ``can.BusABC`` and a mapping (path or SignalMapping; ``db`` defaults to the DBC it names).
    Inputs go stale after ``stale_periods`` model periods (one lost frame is bridged, two are not).
    With ``with_slot`` a SlotWriter (``app.writer.name``) is created and owned by the app."""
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
    model, stage2_model, loaded = load_traction_models(bundle, stage2=stage2, backend=backend)
    source = writer = None
    try:
        rate = kwargs.get("rate_hz") or (model.manifest.rate_hz if getattr(model, "manifest", None) is not None else None)
        if not rate:
            raise EdgeValueError("the bundle has no rate_hz; pass rate_hz=")
        source = CanSource(bus, db, mapping, clock=clock, stale_after_s=stale_periods / float(rate))
        if with_slot:
            from edge.control.handoff import SlotWriter

            writer = SlotWriter(SLOT_FIELDS, name=slot_name, clock=clock, label="traction_state")
        return TractionDetector(model, source, stage2=stage2_model, writer=writer, clock=clock, own_writer=True,
                                own_models=loaded, **kwargs)
    except BaseException:
        if source is not None:
            source.close()
        if writer is not None:
            writer.close()
        for m in loaded:
            m.close()
        raise


# --------------------------------------------------------------------------------------------------
# ``edge run traction``
# --------------------------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bundle", nargs="?", default=DEFAULT_BUNDLE,
                        help=f"the detector bundle: single-stage (traction_gru) or stage 1 (default {DEFAULT_BUNDLE}, "
                             "which brings its stage 2)")
    parser.add_argument("--stage2", default=None, help="stage-2 bundle (default: the one the stage-1 bundle names, beside it)")
    parser.add_argument("--sim", action="store_true", help="run against the HIL (hil_sim.rigs.traction): FS plant, virtual ECU, edge_sim CAN")
    parser.add_argument("--mapping", help="CAN mapping JSON (features, outputs, dbc); --sim uses the shipped formula_student mapping")
    parser.add_argument("--dbc", help="DBC file (default: the one the mapping names)")
    parser.add_argument("--interface", default="socketcan", help="python-can interface (default socketcan)")
    parser.add_argument("--channel", default="can0", help="CAN channel (default can0)")
    parser.add_argument("--backend", default="auto", help="auto | onnx | tflite (default auto: INT8 TFLite when available)")
    parser.add_argument("--threshold", type=float, default=None, help="stage-1 P(EVENT) threshold (default: the bundle's tuned one)")
    parser.add_argument("--duration", type=float, default=None, help="seconds to run (default: until Ctrl-C; --sim: the scenario)")
    parser.add_argument("--slot", default=None, help="shared-memory slot name for the state (default: a fresh name, printed)")
    parser.add_argument("--scenario", default="powerover", help="--sim: standstill | lockup | powerover | liftoff | understeer")
    parser.add_argument("--frame-loss", default=None, metavar="ONSET:DURATION[:P]",
                        help="--sim: drop FS_WHEEL_SPEEDS frames from ONSET s for DURATION s with probability P (default 1)")
    parser.add_argument("--plot", default=None, help="--sim: write the slip, the state and the probabilities to this PNG")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")


def run(args: argparse.Namespace) -> int:
    if args.sim:
        from hil_sim.rigs.traction import run_from_args  # the HIL wiring lives in hil_sim, imported only for --sim

        return run_from_args(args)
    if not args.mapping:
        raise EdgeValueError("edge run traction: --mapping is required on a device (the JSON that maps your DBC's signals "
                             "to the detector's raw channels and outputs)")
    from edge.drivers.can_source import load_database, open_can_bus

    bus = open_can_bus(args.interface, args.channel)
    try:
        db = load_database(args.dbc) if args.dbc else None
        with open_traction_detector(args.bundle, bus, args.mapping, stage2=args.stage2, db=db, backend=args.backend,
                                    slot_name=args.slot, threshold=args.threshold) as app:
            print(f"edge run traction: {'two-stage' if app.two_stage else 'single-stage'} "
                  f"{app.model.selection.backend} {app.model.selection.artifact} at {app.rate_hz:g} Hz; "
                  f"state slot {app.writer.name!r}", file=sys.stderr, flush=True)
            loop_stats = app.run(duration_s=args.duration)
            result = {"loop": str(loop_stats), "detector": app.stats.as_dict()}
    finally:
        bus.shutdown()
    print(json.dumps(result, indent=2) if args.json else f"{result['loop']}\n{result['detector']}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="edge run traction", description="the Formula-Student traction-loss detector")
    add_arguments(parser)
    return run(parser.parse_args(argv))
