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
3. **a full window** (20 consecutive good samples, 1 s) inside the bundle's training envelope
   (:mod:`edge.runtime.envelope`: every row's Mahalanobis distance and per-feature range against the
   training windows, checked by :class:`~edge.apps.can_estimator.CanEstimator` on the model it runs
   first: the single stage or stage 1) runs the model: the single-stage GRU's
   softmax over GRIP + five events, or the two-stage pair — P(EVENT) from stage 1, which event from
   stage 2, P(GRIP) = 1 − P(EVENT), P(event k) = P(EVENT)·P₂(k) — and the live state machine
   (:class:`TractionStateMachine`) updates;
4. **otherwise** (window not full, bad sample, window outside the envelope — a car or a condition unlike
   the training family's; counted in ``stats.out_of_envelope`` — model failure) no detection is claimed,
   so an out-of-envelope window is never called an event: the state is
   ``UNKNOWN`` (0), ``StateValid`` = 0, probabilities 0 on CAN and NaN in the slot, and the state
   machine starts afresh once the window is full again.

Out every cycle: ``FS_TRACTION_STATE`` {State, StateValid, ProbGrip … ProbUndersteer, AliveCounter}
and the slot (:data:`SLOT_FIELDS`, stamped with the oldest input's receive time). The loop's safe
action (every exit) publishes ``UNKNOWN``, invalid. The cycle is every CAN estimator's
(:mod:`edge.apps.can_estimator`); given a flash target directory instead of a bundle, a newly flashed
stage 1 (or single-stage model) takes over between cycles (hot reload); stage 2 stays the one loaded
at start-up.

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

import logging
import os
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from edge.apps.can_estimator import CanEstimator, EstimatorStats, open_can_estimator
from edge.apps.traction_features import CLASSES, EVENT_CLASSES, N_FEATURES, RAW_CHANNELS, TractionFeatures
from edge.errors import EdgeValueError

log = logging.getLogger("edge.apps.traction")

#: State codes on CAN and in the slot: 0 UNKNOWN (no valid window), then CLASSES in order.
STATES = ("UNKNOWN",) + CLASSES
UNKNOWN, GRIP = 0, 1
#: Probability outputs (mapping names), in CLASSES order.
PROB_OUTPUTS = tuple(f"p_{c.lower()}" for c in CLASSES)
STATE_OUTPUT, VALID_OUTPUT, COUNTER_OUTPUT = "traction_state", "state_valid", "alive_counter"
#: The slot's fields, in order.
SLOT_FIELDS = ("state",) + PROB_OUTPUTS + ("valid",)
#: ``edge run traction``'s bundle: the single-stage GRU, which misses fewer events than the two-stage pair
#: (``traction_stage1`` + ``traction_stage2``) on the held-out runs; see :data:`DEFAULT_BUNDLE_WHY`.
DEFAULT_BUNDLE = os.path.join("models", "traction_gru.edgebundle")
#: Why :data:`DEFAULT_BUNDLE` is the single stage, in the figures that decided it (models/README.md,
#: held-out table, INT8 TFLite): what ``edge run traction --help`` says.
DEFAULT_BUNDLE_WHY = ("the single-stage GRU: on the held-out runs it misses fewer event windows than the two-stage "
                      "pair (INT8 TFLite: 73 vs 168 false negatives, events detected 50/50 vs 49/50; held-out cars' "
                      "event recall 0.891 / 0.788 / 0.906 vs 0.835 / 0.629 / 0.851; models/README.md); the pair raises "
                      "fewer false alarms (held-out cars' GRIP false-alarm rate 0.2-0.6 % vs 1.6-4.0 %): pass "
                      "models/traction_stage1.edgebundle to run it")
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
class DetectorStats(EstimatorStats):
    """The estimator counters (:class:`~edge.apps.can_estimator.EstimatorStats`; ``inferences`` is
    ``estimates``: model runs) plus ``window_resets`` (bad samples that emptied the ring) and
    ``events_started`` (state machine GRIP → event)."""

    window_resets: int = 0
    events_started: int = 0

    @property
    def inferences(self) -> int:
        return self.estimates

    def as_dict(self) -> dict[str, Any]:
        return {**super().as_dict(), "inferences": self.inferences}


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


class TractionDetector(CanEstimator):
    """Traction state from CAN at the model's rate; see the module docstring for the cycle.

    ``model``: an ``edge.runtime`` model over a (1, 20, 29) window of
    :data:`~edge.apps.traction_features.FEATURES` — the single-stage GRU (classes = CLASSES) or, with
    ``stage2``, stage 1 (classes GRIP, EVENT) and stage 2 (classes EVENT_CLASSES). ``threshold``:
    stage 1's P(EVENT) threshold (default: the bundle's tuned one); it is also the state machine's
    entry threshold unless ``enter_threshold`` is given. ``source``: a CanSource whose mapping has the
    raw channels as features and the FS_TRACTION_STATE outputs. ``writer``: an optional SlotWriter
    with :data:`SLOT_FIELDS`. ``own_models``: models the detector closes with itself (e.g. a stage 2
    it was opened with). The other options (``clock``, ``rate_hz``, ``reloader`` of stage 1,
    ``own_writer``…) are :class:`~edge.apps.can_estimator.CanEstimator`'s.
    """

    app_name = "traction detector"
    output_names = (STATE_OUTPUT,) + PROB_OUTPUTS
    slot_fields = SLOT_FIELDS
    valid_output = VALID_OUTPUT
    signal_dtype = np.float64   # the features are the training set's code over float64 samples

    def __init__(self, model: Any, source: Any, *, stage2: Any = None, threshold: float | None = None,
                 enter_threshold: float | None = None, exit_threshold: float | None = None, enter_cycles: int = 2,
                 exit_cycles: int = 3, own_models: Sequence[Any] = (), **options: Any):
        self._own_models: tuple[Any, ...] = ()
        self.stage2 = stage2
        self._threshold_option = threshold
        super().__init__(model, source, list(RAW_CHANNELS), **options)
        self._enter_option = enter_threshold
        enter = enter_threshold if enter_threshold is not None else (self.threshold or 0.5)
        self.state_machine = TractionStateMachine(enter, exit_threshold, enter_cycles, exit_cycles)

        # Preallocated per-cycle state. The ring holds every feature row twice (at k and k + 20), so
        # the window ending at any slot is one contiguous (1, 20, 29) view; the 20 views are made once.
        self._ring = np.zeros((2 * WINDOW, N_FEATURES), dtype=np.float32)
        self._views = [self._ring[k + 1:k + 1 + WINDOW][None] for k in range(WINDOW)]
        self._head = WINDOW - 1     # slot of the newest row
        self._fill = 0
        self._features = TractionFeatures()
        self._probs = np.empty(len(CLASSES), dtype=np.float64)
        self._p_stage1 = np.empty(2, dtype=np.float64)
        self._nan_probs = np.full(len(CLASSES), np.nan)
        self._raw_class = -1
        self._counter = 0
        self.stats = DetectorStats()
        self._own_models = tuple(own_models)

    @property
    def can_outputs(self) -> tuple[str, ...]:
        return (STATE_OUTPUT, VALID_OUTPUT, COUNTER_OUTPUT) + PROB_OUTPUTS

    def close(self) -> None:
        """Close the source (the caller owns its bus), the owned writer and reloader and the models in
        ``own_models``. Safe to call twice."""
        try:
            super().close()
        finally:
            models, self._own_models = self._own_models, ()
            for m in models:
                m.close()

    # ---- the model(s) ------------------------------------------------------------------------
    def _bind_outputs(self, model: Any) -> None:
        spec = model.inputs[0]
        if tuple(spec.shape) != (1, WINDOW, N_FEATURES):
            raise EdgeValueError(f"the traction model's input must be (1, {WINDOW}, {N_FEATURES}), got {list(spec.shape)}")
        labels = _class_labels(model)
        stage2 = self.stage2
        if stage2 is None:
            if labels != CLASSES:
                hint = " (a stage-1 bundle: pass its stage 2)" if labels == ("GRIP", "EVENT") else ""
                raise EdgeValueError(f"a single-stage traction model must have classes {list(CLASSES)}, got {list(labels)}{hint}")
            self.two_stage = False
            self.threshold = None
            return
        if labels != ("GRIP", "EVENT"):
            raise EdgeValueError(f"stage 1 must have classes ['GRIP', 'EVENT'], got {list(labels)}")
        if _class_labels(stage2) != EVENT_CLASSES:
            raise EdgeValueError(f"stage 2 must have classes {list(EVENT_CLASSES)}, got {list(_class_labels(stage2))}")
        if tuple(stage2.inputs[0].shape) != (1, WINDOW, N_FEATURES):
            raise EdgeValueError(f"stage 2's input must be (1, {WINDOW}, {N_FEATURES}), got {list(stage2.inputs[0].shape)}")
        t = self._threshold_option if self._threshold_option is not None else two_stage_threshold(model)
        if t is None:
            raise EdgeValueError("the stage-1 bundle carries no tuned threshold (training.two_stage.threshold); pass threshold=")
        if not 0.0 < t < 1.0:
            raise EdgeValueError(f"threshold must be in (0, 1), got {t}")
        self.two_stage = True
        self.threshold = float(t)

    def _on_model_swap(self) -> None:
        """A newly flashed stage 1 may carry another tuned threshold: take it (and, unless the entry
        threshold was given, the state machine's entry and exit thresholds derived from it)."""
        before = self.threshold
        self._bind_outputs(self.model)
        if self.threshold != before and self._enter_option is None:
            sm = self.state_machine
            ratio = sm.exit_threshold / sm.enter_threshold
            sm.enter_threshold, sm.exit_threshold = self.threshold, ratio * self.threshold

    def _infer(self, window: np.ndarray) -> tuple[float, ...]:
        """P over CLASSES from the window (into ``self._probs``); the model's own class decision
        goes to ``self._raw_class``."""
        p = self._probs
        if not self.two_stage:
            _softmax_into(self.model(window).reshape(-1), p)
            self._raw_class = int(np.argmax(p))
        else:
            p1 = self._p_stage1
            _softmax_into(self.model(window).reshape(-1), p1)
            _softmax_into(self.stage2(window).reshape(-1), p[1:])     # stage 2's softmax lands in p[1:]
            p_event = float(p1[1])
            p[1:] *= p_event
            p[0] = 1.0 - p_event
            self._raw_class = 1 + int(np.argmax(p[1:])) if p_event >= self.threshold else 0
        return tuple(float(v) for v in p)

    # ---- the cycle's app parts ---------------------------------------------------------------
    def _on_gap(self) -> None:
        if self._fill or self.stats.window_resets == 0:
            self.stats.window_resets += 1
        self._fill = 0
        self._features.reset()  # their rate-of-change terms would otherwise span the gap

    def _model_input(self, signals: np.ndarray) -> tuple[str, str, Any]:
        row = self._features.update(signals)
        self._head = (self._head + 1) % WINDOW
        self._ring[self._head] = row
        self._ring[self._head + WINDOW] = row
        self._fill = min(self._fill + 1, WINDOW)
        if self._fill < WINDOW:
            return "filling window", f"window filling ({self._fill}/{WINDOW} samples)", None
        return "", "", self._views[self._head]

    def _on_valid_cycle(self, values: tuple[float, ...], resumed: bool) -> tuple[float, ...]:
        """Step the debounced state machine (afresh after invalid cycles); publish (state, P...)."""
        if resumed:
            self.state_machine.reset()
        before = self.state_machine.state
        state = self.state_machine.update(self._probs)
        if before == GRIP and state != GRIP:
            self.stats.events_started += 1
            log.info("traction: %s (P(event) %.2f)", STATES[state], 1.0 - self._probs[0])
        return (float(state), *values)

    def _invalid_outputs(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """No detection is claimed: UNKNOWN with probabilities 0 on CAN, NaN probabilities in the slot."""
        return (float(UNKNOWN),) + (0.0,) * len(CLASSES), (float(UNKNOWN),) + (np.nan,) * len(CLASSES)

    def _can_message(self, values: tuple[float, ...], valid: bool) -> dict[str, float]:
        message = super()._can_message(values, valid)
        message[COUNTER_OUTPUT] = float(self._counter)
        self._counter = (self._counter + 1) % 16
        return message

    def _estimate(self, now: float, values: tuple[float, ...], valid: bool, reason: str, signals: np.ndarray,
                  stale: np.ndarray, input_age_s: float) -> Detection:
        if valid:
            return Detection(now, self.state_machine.state, True, self._probs.copy(), self._raw_class, self._fill, "",
                             signals.copy())
        return Detection(now, UNKNOWN, False, self._nan_probs.copy(), -1, self._fill, reason, signals.copy())

    def summary(self) -> dict[str, Any]:
        return {"detector": self.stats.as_dict()}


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


def open_traction_detector(bundle: Any, bus: Any, mapping: Any, *, stage2: Any = None, backend: str = "auto",
                           slot_label: str = "traction_state", **options: Any) -> TractionDetector:
    """Build the app from a bundle (path or loaded model; a stage-1 bundle brings its stage 2) or a
    flash target directory (hot reload of stage 1 or the single-stage model; a two-stage detector
    then needs ``stage2``, a bundle path or a loaded model), a ``can.BusABC`` and a mapping; see
    :func:`~edge.apps.can_estimator.open_can_estimator` for the options (``db``, ``clock``,
    ``slot_name``, ``with_slot``, ``stale_periods`` = 2.5 model periods: one lost frame is bridged,
    two are not, ``reload_options``) and :class:`TractionDetector` for the app's own. The models
    this call loads are closed with the app; a caller's stay open."""
    if isinstance(bundle, (str, os.PathLike)) and os.path.isdir(bundle):
        model, loaded = bundle, ()      # open_can_estimator watches the directory for stage 1
        if isinstance(stage2, (str, os.PathLike)):
            from edge.runtime import load

            stage2 = load(stage2, backend=backend, num_threads=1)
            loaded = (stage2,)
    else:
        model, stage2, loaded = load_traction_models(bundle, stage2=stage2, backend=backend)
    try:
        return open_can_estimator(TractionDetector, model, bus, mapping, backend=backend, slot_label=slot_label,
                                  stage2=stage2, own_models=loaded, **options)
    except BaseException:
        for m in loaded:
            m.close()
        raise
