"""The training envelope of a model's input window: is this input like the ones the model learnt from?

The range guard (:mod:`edge.runtime.range_guard`) checks each feature on its own; a window can keep
every feature inside its range and still be unlike any training window (a roll rate that fits the
lateral acceleration of another vehicle). The envelope adds a Mahalanobis distance over the
normalised features, d = ‖W·((x − mean)/scale)‖, with W a whitening matrix (W·Wᵀ = C⁻¹, C the
training windows' correlation, ridge-regularised so constant features cannot make it singular), and
a threshold set at export from the training set's distance quantile.

The export (``export.pipeline_stages``) writes it into every input of layout NC (batch, features) or
NTC (batch, time, features: the envelope is over each time step's row, an input's distance is its
largest row's) as
``inputs[i].envelope`` — plain JSON numbers, never pickle::

    {"kind": "mahalanobis", "mean": [...], "scale": [...], "whitening": [[...], ...],
     "threshold": 9.1, "quantile": 0.999, "threshold_factor": 1.25, "ridge": 1e-06,
     "distance_quantiles": {"0.5": ..., "0.99": ..., "0.999": ..., "1": ...}, "samples": 1500, "source": "..."}

An input window is *inside* when its distance is at most ``threshold`` and every feature lies in the
manifest's ``training_range`` widened by ``range_margin`` of its span (10 % by default, as the range
guard). Bundles exported before the envelope have none: :func:`envelope_of` returns None and the app
runs without this check (``edge info`` says so).

Cost per call (one row of k features): a subtract and multiply, one k×k matrix–vector product and a
dot product on preallocated buffers, and two comparisons for the ranges; nothing allocated.

Example::

    envelope = envelope_of(model)            # None for an old bundle
    if envelope is not None and not envelope.inside(x):
        print(envelope.reason())             # distance and the features out of range
"""

from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import numpy as np

from edge.errors import BundleError

ENVELOPE_KIND = "mahalanobis"


class InputEnvelope:
    """One input's envelope (see the module docstring): :meth:`inside` on a (1, k) or (k,) window."""

    def __init__(self, name: str, feature_names: Sequence[str], mean: np.ndarray, scale: np.ndarray,
                 whitening: np.ndarray, threshold: float, low: np.ndarray | None, high: np.ndarray | None,
                 record: Mapping[str, Any] | None = None):
        self.name = name
        self.feature_names = tuple(feature_names)
        self.mean = np.ascontiguousarray(mean, np.float64)
        self.inv_scale = np.ascontiguousarray(1.0 / np.asarray(scale, np.float64))
        self.whitening = np.ascontiguousarray(whitening, np.float64)
        self.whitening_t = np.ascontiguousarray(self.whitening.T)
        self.threshold = float(threshold)
        self.low, self.high = low, high
        self.record = dict(record or {})
        k = len(self.mean)
        self._z = self._w = np.empty((1, k))
        self._below = self._above = np.zeros((1, k), np.bool_)
        self._sq = np.empty(1)
        self.distance(self.mean)  # allocate the one-row buffers
        self.last_distance = math.nan
        self.checks = 0
        self.outside_count = 0

    @property
    def width(self) -> int:
        return len(self.mean)

    def distance(self, x: Any) -> float:
        """The Mahalanobis distance of one input (physical units): a (1, k) or (k,) row, or a (1, T, k)
        window of T rows, whose largest row distance it is."""
        flat = np.asarray(x, np.float64).reshape(-1)
        if flat.size == 0 or flat.size % self.width:
            raise BundleError(f"envelope of input {self.name!r}: expected rows of {self.width} features, "
                              f"got {flat.size} values; pass the model input")
        rows = flat.size // self.width
        if self._z.shape[0] != rows:  # once per window length: the buffers are reused from then on
            self._z, self._w = np.empty((rows, self.width)), np.empty((rows, self.width))
            self._below, self._above = np.zeros((rows, self.width), np.bool_), np.zeros((rows, self.width), np.bool_)
            self._sq = np.empty(rows)
        z, w = self._z, self._w
        np.subtract(flat.reshape(rows, self.width), self.mean, out=z)
        np.multiply(z, self.inv_scale, out=z)
        np.matmul(z, self.whitening_t, out=w)
        np.multiply(w, w, out=w)
        np.add.reduce(w, axis=1, out=self._sq)
        return float(math.sqrt(float(self._sq.max())))

    def inside(self, x: Any) -> bool:
        """Whether the input is inside the envelope (distance and per-feature ranges); counts the check."""
        self.last_distance = d = self.distance(x)
        outside = not d <= self.threshold  # NaN is outside
        if self.low is not None:
            rows = np.asarray(x, np.float64).reshape(self._below.shape)
            np.less(rows, self.low, out=self._below)
            np.greater(rows, self.high, out=self._above)
            np.logical_or(self._below, self._above, out=self._below)
            outside = outside or bool(np.logical_or.reduce(self._below, axis=None))
        self.checks += 1
        self.outside_count += outside
        return not outside

    def features_out_of_range(self) -> list[str]:
        """The features outside their range in the last :meth:`inside` (empty without ranges)."""
        if self.low is None:
            return []
        return [self.feature_names[i] for i in np.flatnonzero(self._below.any(axis=0))]

    def reason(self) -> str:
        """Why the last window was outside, for an app's validity reason."""
        out = self.features_out_of_range()
        ranges = f"; outside the training range: {out[:6]}" if out else ""
        return (f"input window outside the training envelope: Mahalanobis distance {self.last_distance:.3g} "
                f"(threshold {self.threshold:.3g}){ranges}")

    def summary(self) -> str:
        """One line for ``edge info``."""
        r = self.record
        return (f"{self.name}: {r.get('kind', ENVELOPE_KIND)} distance over {self.width} features, threshold "
                f"{self.threshold:.4g} ({r.get('threshold_factor', 1)} x the {r.get('quantile', '?')} quantile of "
                f"{r.get('samples', '?')} training windows), per-feature ranges "
                + ("on" if self.low is not None else "off"))


def envelope_from_entry(entry: Mapping[str, Any], spec: Any, source: str, range_margin: float = 0.1) -> InputEnvelope | None:
    """The envelope recorded in one manifest input entry (``entry``, its raw dict; ``spec`` its
    TensorSpec), or None when it records none. A malformed record raises :class:`BundleError`."""
    record = entry.get("envelope") if isinstance(entry, Mapping) else None
    if record is None:
        return None
    k = int(spec.shape[-1])
    try:
        if record.get("kind") != ENVELOPE_KIND:
            raise ValueError(f"kind must be {ENVELOPE_KIND!r}, got {record.get('kind')!r}")
        mean, scale = _vector(record["mean"], k), _vector(record["scale"], k)
        whitening = np.asarray(record["whitening"], np.float64)
        threshold = float(record["threshold"])
        if whitening.shape != (k, k) or not np.isfinite(whitening).all():
            raise ValueError(f"whitening must be {k}x{k} finite numbers, got shape {whitening.shape}")
        if not (np.all(scale > 0) and math.isfinite(threshold) and threshold > 0):
            raise ValueError("scale and threshold must be > 0")
        low = high = None
        ranges = entry.get("training_range")
        if isinstance(ranges, Mapping):
            lo, hi = _vector(ranges["min"], k), _vector(ranges["max"], k)
            low, high = lo - range_margin * (hi - lo), hi + range_margin * (hi - lo)
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise BundleError(f"{source}: input {spec.name!r}: the envelope record is malformed ({exc}); expected "
                          "kind, mean, scale (k numbers), whitening (k x k) and threshold > 0: re-export the bundle") from exc
    names = spec.feature_names or tuple(str(i) for i in range(k))
    return InputEnvelope(spec.name, names, mean, scale, whitening, threshold, low, high, record)


def _vector(values: Any, k: int) -> np.ndarray:
    array = np.broadcast_to(np.asarray(values, np.float64), (k,))
    if not np.isfinite(array).all():
        raise ValueError(f"expected {k} finite numbers")
    return array.copy()


def envelope_of(model: Any, index: int = 0, range_margin: float = 0.1) -> InputEnvelope | None:
    """The envelope of ``model``'s input ``index`` from its manifest, or None (an old bundle, a bare model file)."""
    manifest = getattr(model, "manifest", None)
    raw = manifest.raw.get("inputs") if manifest is not None else None
    if not isinstance(raw, list) or index >= len(raw):
        return None
    return envelope_from_entry(raw[index], model.inputs[index], getattr(model, "source", "model"), range_margin)


def fit_envelope(samples: np.ndarray, *, quantile: float = 0.999, threshold_factor: float = 1.25,
                 ridge: float = 1e-6, source: str = "") -> dict[str, Any]:
    """The envelope record of ``samples`` (N, k) in physical units: mean, scale (std; 1 for a constant
    feature), the whitening of the ridge-regularised correlation, and the threshold
    ``threshold_factor`` × the samples' own distance ``quantile``. Used by the export for every bundle."""
    x = np.asarray(samples, np.float64).reshape(-1, np.shape(samples)[-1])
    mean = x.mean(axis=0)
    scale = x.std(axis=0)
    scale = np.where(scale > 1e-12 * np.maximum(1.0, np.abs(mean)), scale, 1.0)
    z = (x - mean) / scale
    corr = (z.T @ z) / max(1, len(z) - 1) + ridge * np.eye(x.shape[1])
    # corr⁻¹ = Lᵀ⁻¹·L⁻¹ with corr = L·Lᵀ, so W = L⁻¹ whitens: ‖W·z‖² = zᵀ·corr⁻¹·z
    whitening = np.linalg.inv(np.linalg.cholesky(corr))
    d = np.sqrt(np.einsum("ij,nj->ni", whitening, z) ** 2 @ np.ones(x.shape[1]))
    qs = {"0.5": 0.5, "0.99": 0.99, "0.999": 0.999, "1": 1.0}
    return {
        "kind": ENVELOPE_KIND, "mean": mean.tolist(), "scale": scale.tolist(), "whitening": whitening.tolist(),
        "threshold": float(threshold_factor * np.quantile(d, quantile)), "quantile": quantile,
        "threshold_factor": threshold_factor, "ridge": ridge,
        "distance_quantiles": {k: float(np.quantile(d, q)) for k, q in qs.items()},
        "samples": int(len(x)), "source": source,
    }
