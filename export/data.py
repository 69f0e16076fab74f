"""Calibration and evaluation samples: loading (.npy / .npz / Parquet), checking, splitting.

Samples are in physical units and the user-facing layout (the manifest's), stacked on axis 0:
an input of shape ``[1, 20, 29]`` takes an array ``(N, 20, 29)``.

- ``.npy`` — one array, for a model with one input.
- ``.npz`` — one array per input name; optional ``labels`` (N,) class indices for classification,
  which turn the F1 check into a check against ground truth. Loaded with ``allow_pickle=False``.
- ``.parquet`` — one row per sample: for a 2-D input, columns named by its ``feature_names``;
  otherwise one list column named after the input holding the flattened sample. Optional ``labels``.

Example::

    samples = load_samples("calib.npz", spec, what="calibration")
    calib, evaluation = samples.split_tail(0.2)
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from edge.errors import missing_extra
from export.errors import CalibrationError
from export.spec import ExportSpec

LABELS_KEY = "labels"


@dataclass(frozen=True)
class SampleSet:
    """Samples per input name (physical units, user layout), optional class labels, and their source."""

    inputs: Mapping[str, np.ndarray]
    labels: np.ndarray | None
    source: str

    def __len__(self) -> int:
        return len(next(iter(self.inputs.values())))

    def take(self, index: np.ndarray | slice) -> "SampleSet":
        labels = self.labels[index] if self.labels is not None else None
        return SampleSet({k: v[index] for k, v in self.inputs.items()}, labels, self.source)

    def split_tail(self, fraction: float) -> tuple["SampleSet", "SampleSet"]:
        """Hold back the last ``fraction`` of samples for evaluation. A contiguous tail, not a random
        draw: neighbouring windows of a time series are nearly the same sample, and a random split
        would let the evaluation set leak into calibration."""
        if not 0.0 < fraction < 1.0:
            raise CalibrationError(f"eval fraction must be in (0, 1), got {fraction}")
        n = len(self)
        n_eval = max(1, int(round(n * fraction)))
        return self.take(slice(0, n - n_eval)), self.take(slice(n - n_eval, n))


def load_samples(source: Any, spec: ExportSpec, what: str = "calibration", min_samples: int = 1) -> SampleSet:
    """Load and check samples for ``spec``'s inputs from a path, an array or a dict of arrays."""
    label = str(source) if isinstance(source, (str, os.PathLike)) else f"<{what} arrays>"
    if isinstance(source, (str, os.PathLike)):
        arrays = _read_file(Path(source), spec, what)
    elif isinstance(source, np.ndarray):
        arrays = {spec.inputs[0].name: source} if len(spec.inputs) == 1 else None
        if arrays is None:
            raise CalibrationError(f"{what}: the model has inputs {[t.name for t in spec.inputs]}; pass a dict of arrays by input name")
    elif isinstance(source, Mapping):
        arrays = dict(source)
    elif isinstance(source, SampleSet):
        arrays = dict(source.inputs)
        if source.labels is not None:
            arrays[LABELS_KEY] = source.labels
    else:
        raise CalibrationError(f"{what}: expected a .npy/.npz/.parquet path, an array or a dict of arrays, got {type(source).__name__}")
    return _check(arrays, spec, what, label, min_samples)


def _read_file(path: Path, spec: ExportSpec, what: str) -> dict[str, np.ndarray]:
    if not path.exists():
        raise CalibrationError(f"{what}: file {path} does not exist")
    suffix = path.suffix.lower()
    try:
        if suffix == ".npy":
            if len(spec.inputs) != 1:
                raise CalibrationError(f"{what}: {path} is a single .npy array but the model has inputs "
                                       f"{[t.name for t in spec.inputs]}; use an .npz with one array per input")
            return {spec.inputs[0].name: np.load(path, allow_pickle=False)}
        if suffix == ".npz":
            with np.load(path, allow_pickle=False) as npz:
                return {k: npz[k] for k in npz.files}
    except ValueError as exc:  # object arrays need pickle: refused
        raise CalibrationError(f"{what}: {path} could not be read without pickle ({exc}); save plain numeric arrays") from exc
    except OSError as exc:
        raise CalibrationError(f"{what}: {path} is not a readable numpy file ({exc})") from exc
    if suffix in (".parquet", ".pq"):
        return _read_parquet(path, spec, what)
    raise CalibrationError(f"{what}: unsupported file type {suffix!r} for {path}; use .npy, .npz or .parquet")


def _read_parquet(path: Path, spec: ExportSpec, what: str) -> dict[str, np.ndarray]:
    try:
        import pyarrow.parquet as pq
    except ImportError as exc:
        raise missing_extra("Parquet calibration data (pyarrow)", "export", exc) from exc
    try:
        table = pq.read_table(path)
    except Exception as exc:  # pyarrow raises its own ArrowInvalid etc.
        raise CalibrationError(f"{what}: {path} is not a readable Parquet file ({exc})") from exc
    columns = set(table.column_names)
    out: dict[str, np.ndarray] = {}
    for t in spec.inputs:
        if t.name in columns:
            values = table.column(t.name).to_pylist()
            try:
                arr = np.asarray(values, dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise CalibrationError(f"{what}: column {t.name!r} of {path} is not a list of numbers per row ({exc})") from exc
            size = int(np.prod(t.sample_shape))
            if arr.ndim != 2 or arr.shape[1] != size:
                raise CalibrationError(f"{what}: column {t.name!r} of {path}: expected {size} numbers per row "
                                       f"(a flattened {t.sample_shape} sample), got shape {arr.shape}")
            out[t.name] = arr.reshape((len(arr),) + t.sample_shape)
        elif len(t.sample_shape) == 1 and t.feature_names and set(t.feature_names) <= columns:
            out[t.name] = np.stack([np.asarray(table.column(c).to_pylist(), dtype=np.float64) for c in t.feature_names], axis=1)
        else:
            wanted = f"column {t.name!r}" + (f" or columns {list(t.feature_names)}" if t.feature_names else "")
            raise CalibrationError(f"{what}: {path} has no data for input {t.name!r}: expected {wanted}; it has {sorted(columns)}")
    if LABELS_KEY in columns:
        out[LABELS_KEY] = np.asarray(table.column(LABELS_KEY).to_pylist())
    return out


def _check(arrays: dict[str, Any], spec: ExportSpec, what: str, source: str, min_samples: int) -> SampleSet:
    names = [t.name for t in spec.inputs]
    missing = [n for n in names if n not in arrays]
    if missing:
        raise CalibrationError(f"{what} ({source}): no samples for input(s) {missing}; it has {sorted(arrays)}. "
                               f"Name each array after its input.")
    inputs: dict[str, np.ndarray] = {}
    count = None
    for t in spec.inputs:
        arr = np.asarray(arrays[t.name])
        if not np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.complexfloating):
            raise CalibrationError(f"{what} ({source}): input {t.name!r}: expected real numbers, got dtype {arr.dtype}")
        if arr.shape[1:] != t.sample_shape:
            raise CalibrationError(
                f"{what} ({source}): input {t.name!r}: expected samples of shape (N, {', '.join(map(str, t.sample_shape))}) "
                f"in layout {t.layout} (the manifest's user-facing layout, batch stacked on axis 0), got {arr.shape}"
            )
        finite = np.isfinite(arr).reshape(len(arr), -1).all(axis=1)
        if not finite.all():
            bad = np.flatnonzero(~finite)
            raise CalibrationError(f"{what} ({source}): input {t.name!r}: {len(bad)} of {len(arr)} samples hold NaN or inf "
                                   f"(first at sample {bad[0]}); clean or drop them before export")
        if count is not None and len(arr) != count:
            raise CalibrationError(f"{what} ({source}): inputs have different sample counts ({count} vs {len(arr)} for {t.name!r})")
        count = len(arr)
        inputs[t.name] = arr.astype(np.float32)
    assert count is not None
    if count < min_samples:
        raise CalibrationError(f"{what} ({source}): {count} samples, need at least {min_samples}; "
                               f"quantisation ranges from too few samples clip real inputs. Give more real samples.")
    labels = None
    if LABELS_KEY in arrays:
        labels = np.asarray(arrays[LABELS_KEY])
        if labels.shape != (count,) or not np.issubdtype(labels.dtype, np.integer):
            raise CalibrationError(f"{what} ({source}): labels: expected ({count},) integer class indices, got {labels.shape} {labels.dtype}")
        n_classes = spec.outputs[0].shape[-1]
        if labels.min() < 0 or labels.max() >= n_classes:
            raise CalibrationError(f"{what} ({source}): labels must be class indices in 0..{n_classes - 1}, got {labels.min()}..{labels.max()}")
    return SampleSet(inputs, labels, source)
