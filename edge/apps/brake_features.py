"""Running-window features for the EV brake-pressure estimator (seed 002), numpy only, O(1) per sample.

Seed 002 feeds its MLP the CAN signals (vehicle speed, motor speed and torque, battery voltage,
current and SoC) plus "the mean and standard deviations of some vehicle states". Here those are
sliding-window statistics over the last ``n`` samples at the bundle's rate, and **the feature names
are the layout**: the bundle's input ``feature_names`` say which features the model was trained on,
and :meth:`WindowFeatures.from_names` rebuilds exactly that computation on the device, so the recipe
that builds the dataset and the app that feeds the model cannot disagree. A name is

- ``<signal>``: the signal's latest value (a mapping feature name, e.g. ``vehicle_speed_mps``);
- ``<signal>.mean[<n>]`` / ``<signal>.std[<n>]``: mean / population standard deviation of the signal
  over the last ``n`` samples (the current one included), in the signal's unit.

The 0..1 scaling the seed applies is *not* here: it is the bundle's ``minmax`` input normalisation
(the training ranges), which ``edge.runtime`` applies inside the model call. :class:`TrainedRange`
reads those ranges back to tell when a signal leaves the envelope the model was trained on.

Statistics are exact sliding Welford updates on a preallocated ring buffer: each :meth:`push` costs
the same whatever the window (no per-sample allocation, no re-summing). Until ``n`` samples have
been pushed since the last :meth:`reset`, a window's statistics cover the samples so far; a
feature vector is :attr:`~WindowFeatures.ready` only once the longest window is full, and the
training set keeps only ready rows, so the model never sees a partial window. A gap in the input
(a stale frame, a NaN) has no place in a window of consecutive samples: the caller resets, and the
features are ready again after the longest window has refilled.

Both ``(signals,)`` vectors (the device, batch 1) and ``(batch, signals)`` arrays (the dataset
builder, every run of a simulated batch at once) go through the same code.

Example::

    feats = WindowFeatures.from_names(["vehicle_speed_mps", "vehicle_speed_mps.mean[50]"])
    row = feats.push(np.array([12.0]))     # one sample of feats.signals, in order
    feats.ready                            # False until 50 samples are in
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any, Iterable, Sequence

import numpy as np

from edge.errors import EdgeValueError

_WINDOWED = re.compile(r"^(?P<signal>[^\[\]]+)\.(?P<stat>mean|std)\[(?P<n>[0-9]+)\]$")


def window_feature_name(signal: str, stat: str, samples: int) -> str:
    """The feature name of ``stat`` ("mean" or "std") of ``signal`` over ``samples`` samples."""
    if stat not in ("mean", "std"):
        raise EdgeValueError(f"stat must be 'mean' or 'std', got {stat!r}")
    return f"{signal}.{stat}[{int(samples)}]"


class RunningWindowStats:
    """Sliding-window mean and population std of ``channels`` signals over several window lengths.

    One ring buffer of the longest window serves every window; ``push`` updates each window's mean
    and sum of squared deviations M2 by the sliding Welford recurrence (add the new sample, drop the
    one ``n`` samples back), O(windows × channels) per sample with no allocation. Values are
    float64. ``batch`` independent streams (runs) are updated together; a pushed sample is
    ``(channels,)`` when ``batch`` is None, else ``(batch, channels)``.

    Example::

        stats = RunningWindowStats(channels=2, windows=(10, 50))
        stats.push(np.array([1.0, 2.0])); stats.mean[1], stats.std[1]    # window 50, both channels
    """

    def __init__(self, channels: int, windows: Sequence[int], batch: int | None = None):
        windows = tuple(int(w) for w in windows)
        if channels < 1 or not windows or min(windows) < 1:
            raise EdgeValueError(f"need channels >= 1 and window lengths >= 1 sample, got {channels} and {list(windows)}")
        if batch is not None and batch < 1:
            raise EdgeValueError(f"batch must be None or >= 1, got {batch}")
        self.channels = int(channels)
        self.windows = windows
        self.batch = batch
        self.capacity = max(windows)
        shape = (channels,) if batch is None else (batch, channels)
        self._shape = shape
        self._buffer = np.zeros((self.capacity, *shape))
        #: (windows, *shape): each window's running mean and M2 (sum of squared deviations)
        self.mean = np.zeros((len(windows), *shape))
        self._m2 = np.zeros((len(windows), *shape))
        self.std = np.zeros((len(windows), *shape))
        self._delta = np.zeros(shape)
        self._scratch = np.zeros(shape)
        self._old_mean = np.zeros(shape)
        # the steady state (every window full) updates all windows at once, with the same float64
        # operations in the same order as the per-window loop, so both give identical bits
        self._window_len = np.array(windows, dtype=np.float64).reshape((len(windows),) + (1,) * len(shape))
        self._all_d = np.zeros((len(windows), *shape))
        self._all_s = np.zeros((len(windows), *shape))
        self._all_old = np.zeros((len(windows), *shape))
        self._all_old_mean = np.zeros((len(windows), *shape))
        self._vector_ok = min(windows) > 1
        self.count = 0            # samples pushed since reset (saturates at the longest window)
        self._pos = 0

    def reset(self) -> None:
        """Forget every sample (the next push starts a fresh window)."""
        self.count = 0
        self._pos = 0
        self.mean.fill(0.0)
        self._m2.fill(0.0)
        self.std.fill(0.0)

    @property
    def full(self) -> bool:
        """True once the longest window holds ``capacity`` samples."""
        return self.count >= self.capacity

    def push(self, x: np.ndarray) -> None:
        """Add one sample (``(channels,)`` or ``(batch, channels)``, finite) to every window."""
        x = np.asarray(x, dtype=np.float64)
        if x.shape != self._shape:
            raise EdgeValueError(f"expected a sample of shape {self._shape}, got {x.shape}")
        cap = self.capacity
        if self._vector_ok and self.count >= cap:
            self._push_full(x)
            return
        d, s, old_mean = self._delta, self._scratch, self._old_mean
        for k, w in enumerate(self.windows):
            mean, m2 = self.mean[k], self._m2[k]
            if w == 1:                    # exact by definition (the update below would leave rounding in m2)
                mean[...] = x
                m2.fill(0.0)
            elif self.count < w:          # still filling: Welford's growing update
                np.subtract(x, mean, out=d)
                np.divide(d, self.count + 1, out=s)
                mean += s
                np.subtract(x, mean, out=s)
                s *= d
                m2 += s
            else:                         # full: replace the sample w back by x
                _replace_oldest(x, self._buffer[(self._pos - w) % cap], mean, m2, w, d, s, old_mean)
            np.divide(m2, min(self.count + 1, w), out=self.std[k])
            np.sqrt(self.std[k], out=self.std[k])
        self._buffer[self._pos] = x
        self._pos = (self._pos + 1) % cap
        if self.count < cap:
            self.count += 1

    def _push_full(self, x: np.ndarray) -> None:
        """:meth:`push` once every window is full: the loop's "full" branch for all windows at once."""
        cap, d, s, old, old_mean = self.capacity, self._all_d, self._all_s, self._all_old, self._all_old_mean
        mean, m2, w = self.mean, self._m2, self._window_len
        np.take(self._buffer, [(self._pos - n) % cap for n in self.windows], axis=0, out=old)
        _replace_oldest(x, old, mean, m2, w, d, s, old_mean)
        np.divide(m2, w, out=self.std)
        np.sqrt(self.std, out=self.std)
        self._buffer[self._pos] = x
        self._pos = (self._pos + 1) % cap


def _replace_oldest(x: np.ndarray, old: np.ndarray, mean: np.ndarray, m2: np.ndarray, w: Any, d: np.ndarray,
                    s: np.ndarray, old_mean: np.ndarray) -> None:
    """Welford's sliding update, in place: full windows of ``w`` samples with running ``mean`` and sum
    of squared deviations ``m2`` get ``x`` in place of their oldest sample ``old``. ``d``, ``s`` and
    ``old_mean`` are scratch arrays of the same shape (no allocation per sample)."""
    old_mean[...] = mean
    np.subtract(x, old, out=d)
    np.divide(d, w, out=s)
    mean += s
    # M2' = M2 + (x − old)·(x − mean' + old − mean)
    np.subtract(x, mean, out=s)
    s += old
    s -= old_mean
    s *= d
    m2 += s
    np.maximum(m2, 0.0, out=m2)   # rounding may leave −1e-17 on a constant signal


@dataclass(frozen=True)
class FeatureLayout:
    """What the model's input columns are: per column either a raw signal or (signal, stat, window)."""

    names: tuple[str, ...]
    signals: tuple[str, ...]                      # the distinct raw signals needed, in first-use order
    columns: tuple[tuple[str, str, int], ...]     # per feature: (signal, "value" | "mean" | "std", window)

    @classmethod
    def parse(cls, names: Iterable[str]) -> "FeatureLayout":
        names = tuple(str(n) for n in names)
        if not names:
            raise EdgeValueError("a feature layout needs at least one feature name")
        if len(set(names)) != len(names):
            raise EdgeValueError(f"feature names must be unique, got {list(names)}")
        signals: list[str] = []
        columns = []
        for name in names:
            m = _WINDOWED.match(name)
            if m:
                signal, stat, n = m["signal"], m["stat"], int(m["n"])
                if n < 1:
                    raise EdgeValueError(f"feature {name!r}: the window must be >= 1 sample")
            else:
                if any(c in name for c in "[]"):
                    raise EdgeValueError(f"feature {name!r}: expected SIGNAL, SIGNAL.mean[N] or SIGNAL.std[N]")
                signal, stat, n = name, "value", 1
            if signal not in signals:
                signals.append(signal)
            columns.append((signal, stat, n))
        return cls(names, tuple(signals), tuple(columns))

    @property
    def longest_window(self) -> int:
        return max(n for _s, _k, n in self.columns)


class WindowFeatures:
    """Raw signals in, the model's feature vector out (see the module docstring).

    ``layout``: a :class:`FeatureLayout` or feature names. ``batch``: None for one stream (the
    device), else the number of parallel runs. :attr:`signals` is the order :meth:`push` expects.

    Example::

        feats = WindowFeatures.from_names(model.inputs[0].feature_names)
        row = feats.push(raw)              # (len(feats.signals),) → (len(feats.names),) float32
        if feats.ready: y = model(row[None])
    """

    def __init__(self, layout: FeatureLayout | Iterable[str], batch: int | None = None):
        self.layout = layout if isinstance(layout, FeatureLayout) else FeatureLayout.parse(layout)
        self.names = self.layout.names
        self.signals = self.layout.signals
        self.batch = batch
        windowed = sorted({s for s, k, _n in self.layout.columns if k != "value"}, key=self.signals.index)
        windows = sorted({n for _s, k, n in self.layout.columns if k != "value"})
        self._value_src = np.array([self.signals.index(s) for s, k, _n in self.layout.columns if k == "value"], dtype=int)
        self._value_dst = np.array([i for i, (_s, k, _n) in enumerate(self.layout.columns) if k == "value"], dtype=int)
        self._win_src = np.array([self.signals.index(s) for s in windowed], dtype=int)
        self._stats = RunningWindowStats(len(windowed), windows, batch) if windowed else None
        # per statistic, the windowed columns as index arrays: destination column, window, channel
        # (one gather per statistic and sample instead of a Python loop over the columns)
        self._win_cols = {
            stat: tuple(np.array(a, dtype=int) for a in zip(*[(i, windows.index(n), windowed.index(s))
                                                               for i, (s, k, n) in enumerate(self.layout.columns)
                                                               if k == stat], strict=True))
            for stat in ("mean", "std") if any(k == stat for _s, k, _n in self.layout.columns)}
        shape = (len(self.names),) if batch is None else (batch, len(self.names))
        self._out = np.zeros(shape, dtype=np.float32)
        self._sig_shape = (len(self.signals),) if batch is None else (batch, len(self.signals))
        self._count = 0
        self._longest = self.layout.longest_window

    @classmethod
    def from_names(cls, names: Iterable[str], batch: int | None = None) -> "WindowFeatures":
        return cls(FeatureLayout.parse(names), batch)

    @property
    def ready(self) -> bool:
        """True once every window is full (the longest window's samples since the last reset)."""
        return self._count >= self._longest

    @property
    def count(self) -> int:
        """Samples pushed since the last reset (saturates at the longest window)."""
        return self._count

    def reset(self) -> None:
        """Start over (after an input gap): the features are ready again after the longest window."""
        self._count = 0
        if self._stats is not None:
            self._stats.reset()

    def push(self, raw: np.ndarray) -> np.ndarray:
        """Add one sample of :attr:`signals` (finite, physical units) and return the feature vector
        (a reused float32 buffer: copy it to keep it)."""
        raw = np.asarray(raw, dtype=np.float64)
        if raw.shape != self._sig_shape:
            raise EdgeValueError(f"expected the signals {list(self.signals)} as shape {self._sig_shape}, got {raw.shape}")
        out = self._out
        out[..., self._value_dst] = raw[..., self._value_src]
        stats = self._stats
        if stats is not None:
            stats.push(raw[..., self._win_src])
            for stat, (dst, w, c) in self._win_cols.items():
                table = stats.mean if stat == "mean" else stats.std   # (windows, [batch,] channels)
                if self.batch is None:
                    out[dst] = table[w, c]
                else:
                    out[:, dst] = table[w, :, c].T
        if self._count < self._longest:
            self._count += 1
        return out

    def compute(self, signals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A whole record: ``signals`` (batch, T, len(signals)) → features (batch, T, len(names)) and
        the (batch, T) ready mask, streaming through :meth:`push` from a reset (what the device
        computes, sample by sample). Needs ``batch`` set at construction to the first axis."""
        signals = np.asarray(signals, dtype=np.float64)
        if self.batch is None or signals.ndim != 3 or signals.shape[0] != self.batch or signals.shape[2] != len(self.signals):
            raise EdgeValueError(f"expected (batch={self.batch}, T, {len(self.signals)}) signals, got {signals.shape}")
        self.reset()
        steps = signals.shape[1]
        out = np.empty((self.batch, steps, len(self.names)), dtype=np.float32)
        ready = np.zeros((self.batch, steps), dtype=bool)
        for t in range(steps):
            out[:, t] = self.push(signals[:, t])
            ready[:, t] = self.ready
        return out, ready


@dataclass(frozen=True)
class TrainedRange:
    """Per-feature [low, high] the model may be trusted on: the training min..max of a ``minmax``
    normalisation widened by ``margin`` × (max − min) on each side.

    Example::

        envelope = TrainedRange.from_spec(model.inputs[0], margin=0.1)
        envelope.outside(row, columns)     # names of the checked columns outside, [] when inside
    """

    names: tuple[str, ...]
    low: np.ndarray
    high: np.ndarray

    @classmethod
    def from_spec(cls, spec: Any, margin: float = 0.1) -> "TrainedRange":
        """From an input TensorSpec whose normalisation is ``minmax`` (the training ranges)."""
        norm = getattr(spec, "normalisation", None)
        if norm is None or norm.kind != "minmax":
            raise EdgeValueError(f"the trained range needs a 'minmax' input normalisation (the 0..1 scaling); "
                                 f"the bundle's input has {getattr(norm, 'kind', None)!r}")
        if not (margin >= 0 and math.isfinite(margin)):
            raise EdgeValueError(f"margin must be a finite fraction >= 0 of the range, got {margin}")
        lo = np.asarray(norm.offset, dtype=np.float64)
        span = np.asarray(norm.scale, dtype=np.float64)
        return cls(tuple(spec.feature_names or ()), lo - margin * span, lo + span + margin * span)

    def outside(self, row: np.ndarray, columns: np.ndarray | Sequence[int] | None = None) -> list[str]:
        """Names of the features of ``row`` (checked ``columns`` only, default all) outside the range."""
        idx = np.arange(len(self.names)) if columns is None else np.asarray(columns, dtype=int)
        v = np.asarray(row, dtype=np.float64)[idx]
        bad = (v < self.low[idx]) | (v > self.high[idx])
        return [self.names[i] for i in idx[bad]] if bad.any() else []
