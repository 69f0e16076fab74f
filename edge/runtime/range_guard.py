"""The range guard: flag model inputs outside the range the model was trained on.

An input far outside the training range is not an error a shape or finiteness check can see: an INT8
model saturates it silently (a roll rate of 1e6 gave 0.0064) and an FP32 model extrapolates (5929 rad).
The guard is opt-in (``edge.runtime.load(..., range_guard="flag")``) and compares every feature of
the last axis with its range widened by ``range_margin`` (a fraction of the range's span on each side,
default 10 %). Modes:

- ``"off"`` (default): no check, no cost.
- ``"flag"``: the call goes ahead; ``model.out_of_range`` says whether its inputs left the range and
  ``model.range_stats`` counts such calls, per feature too (an app publishes it as a validity flag).
- ``"warn"``: as ``"flag"``, and a warning on the ``edge.runtime`` logger the first time each feature
  leaves its range.
- ``"raise"``: the call is refused with an :class:`~edge.errors.InputError` naming the features.

Where the range comes from, in order (``model.input_ranges[name].source`` says which):

1. the manifest's ``inputs[i].training_range``: ``{"min": [...], "max": [...]}`` in physical units,
   one number per feature of the last axis (or one for all). This is the range to record: the export
   should write the training (or calibration) set's per-feature min and max there;
2. a ``minmax`` normalisation: its min and max are the training range by construction;
3. a ``standard`` normalisation: mean ± 6 standard deviations (an envelope, not a recorded range).

The check runs on the normalised buffer the call computes anyway: two comparisons against
preallocated bounds, an ``or`` and one reduce, nothing allocated. Measured (timeit, the 6-feature test
MLP on onnxruntime, the 2-core VM under a load average of 12, which inflates every figure): the check
8 µs of a 65 µs call, about an eighth.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from edge.bundle import TensorSpec
from edge.errors import BundleError, EdgeValueError, InputError

log = logging.getLogger("edge.runtime")

GUARD_MODES = ("off", "flag", "warn", "raise")
STANDARD_SIGMAS = 6.0  # the envelope a standard normalisation gives when no training_range is recorded


@dataclass(frozen=True)
class InputRange:
    """The range one input's features were trained on: ``low``/``high`` per feature of the last axis,
    physical units, and where it came from (``source``)."""

    low: tuple[float, ...]
    high: tuple[float, ...]
    source: str


@dataclass
class RangeStats:
    """Counters of the guard: ``calls`` checked, ``calls_out_of_range``, and per feature name the
    calls in which that feature was out of range (``by_feature``)."""

    calls: int = 0
    calls_out_of_range: int = 0
    by_feature: dict[str, int] = field(default_factory=dict)


def check_options(mode: str, margin: float) -> tuple[str, float]:
    if mode not in GUARD_MODES:
        raise EdgeValueError(f"range_guard: expected one of {GUARD_MODES}, got {mode!r}")
    try:
        margin = float(margin)
    except (TypeError, ValueError):
        margin = math.nan
    if not (math.isfinite(margin) and margin >= 0):
        raise EdgeValueError(f"range_margin: expected a fraction >= 0 of the range's span (e.g. 0.1), got {margin!r}")
    return mode, margin


def input_range(spec: TensorSpec, entry: Mapping[str, Any] | None, source: str) -> InputRange | None:
    """The range of input ``spec`` (see the module docstring), ``entry`` being its raw manifest object;
    None when neither a training_range nor a normalisation says anything."""
    width = spec.shape[-1]
    recorded = entry.get("training_range") if isinstance(entry, Mapping) else None
    if recorded is not None:
        low, high = (_numbers(recorded, key, width, spec.name, source) for key in ("min", "max"))
        if any(lo > hi for lo, hi in zip(low, high, strict=True)):
            raise BundleError(f"{source}: input {spec.name!r}: training_range min must not exceed max, "
                              f"got min {list(low)} max {list(high)}")
        return InputRange(low, high, "manifest training_range")
    norm = spec.normalisation
    if norm is None:
        return None
    offset = np.broadcast_to(np.asarray(norm.offset, np.float64), (width,))
    scale = np.broadcast_to(np.asarray(norm.scale, np.float64), (width,))
    if norm.kind == "minmax":
        return InputRange(tuple(offset.tolist()), tuple((offset + scale).tolist()), "minmax normalisation")
    return InputRange(tuple((offset - STANDARD_SIGMAS * scale).tolist()),
                      tuple((offset + STANDARD_SIGMAS * scale).tolist()),
                      f"standard normalisation: mean ± {STANDARD_SIGMAS:g} std (no training_range recorded)")


def _numbers(recorded: Any, key: str, width: int, name: str, source: str) -> tuple[float, ...]:
    values = recorded.get(key) if isinstance(recorded, Mapping) else None
    if isinstance(values, (int, float)) and not isinstance(values, bool):
        values = [values] * width
    ok = (isinstance(values, list) and len(values) in (1, width)
          and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values))
    if ok:
        try:
            floats = [float(v) for v in values]
        except OverflowError:
            ok = False
        else:
            ok = all(math.isfinite(v) for v in floats)
    if not ok:
        raise BundleError(f"{source}: input {name!r}: training_range.{key} must be {width} finite numbers "
                          f"(one per feature) or one for all, got {values!r:.120}")
    return tuple(floats * width if len(floats) == 1 else floats)


class Guard:
    """The check of one input, in the domain of the call's normalised work buffer (``w = x * a + b``)."""

    def __init__(self, spec: TensorSpec, rng: InputRange, margin: float, a: np.ndarray, b: np.ndarray):
        self.spec, self.range = spec, rng
        low, high = np.asarray(rng.low, np.float64), np.asarray(rng.high, np.float64)
        pad = margin * (high - low)
        low, high = low - pad, high + pad
        # a > 0 for every valid manifest (std, span and quantisation scale are positive); min/max keeps it exact anyway
        a, b = a.astype(np.float64), b.astype(np.float64)
        with np.errstate(over="ignore"):  # a bound beyond float32 becomes inf: nothing is outside it
            w_low, w_high = low * a + b, high * a + b
            self.low = np.ascontiguousarray(np.minimum(w_low, w_high).astype(np.float32))
            self.high = np.ascontiguousarray(np.maximum(w_low, w_high).astype(np.float32))
        self.below = np.zeros(spec.shape, np.bool_)
        self.above = np.zeros(spec.shape, np.bool_)
        self.physical = (low, high)

    def outside(self, work: np.ndarray) -> bool:
        below = self.below
        _less(work, self.low, below)
        _greater(work, self.high, self.above)
        _or(below, self.above, below)
        return bool(_any(below, None))  # the ufunc's own reduce: ndarray.any() costs three times more

    def features(self) -> list[str]:
        """The names (or indices) of the features outside the range in the last check."""
        width = self.spec.shape[-1]
        bad = self.below.reshape(-1, width).any(axis=0)  # below | above, as outside() left it
        names = self.spec.feature_names or tuple(str(i) for i in range(width))
        return [names[i] for i in np.flatnonzero(bad)]

    def describe(self, features: list[str]) -> str:
        names = list(self.spec.feature_names or [str(i) for i in range(self.spec.shape[-1])])
        low, high = self.physical
        spans = ", ".join(f"{f} [{low[names.index(f)]:.4g}, {high[names.index(f)]:.4g}]" for f in features[:8])
        return (f"input {self.spec.name!r}: feature(s) {features} outside the range the model was trained on "
                f"(with margin: {spans}; from the {self.range.source}); the estimate is extrapolated or, on "
                "INT8, saturated: treat it as invalid")


_less, _greater, _or, _any = np.less, np.greater, np.logical_or, np.logical_or.reduce


class RangeGuard:
    """The guard of a model's inputs: which inputs it checks, the mode, the counters."""

    def __init__(self, mode: str, guards: list[Guard | None]):
        self.mode = mode
        self.guards = guards
        self.stats = RangeStats()
        self._warned: set[str] = set()

    def after_load(self, flags: list[bool]) -> bool:
        """Count one call whose inputs were checked (``flags``: per input, outside or not); raise in mode
        ``raise``; returns whether any input was outside."""
        stats = self.stats
        stats.calls += 1
        if not any(flags):
            return False
        stats.calls_out_of_range += 1
        messages = []
        for guard, flag in zip(self.guards, flags, strict=True):
            if not flag:
                continue
            features = guard.features()
            for f in features:
                stats.by_feature[f] = stats.by_feature.get(f, 0) + 1
            new = [f for f in features if f not in self._warned]
            if self.mode == "raise" or new:
                messages.append(guard.describe(features))
            if self.mode == "warn" and new:
                self._warned.update(new)
                log.warning("edge.runtime: %s", guard.describe(features))
        if self.mode == "raise":
            raise InputError("; ".join(messages))
        return True
