"""The one model API: float arrays in physical units in, float arrays in output units out.

A :class:`Model` wraps one backend (see ``edge.runtime.backends``) and owns everything around the
backend's ``invoke``: input validation (count, shape, dtype, finiteness) with errors that say what was
expected and what came, normalisation, layout permutation, INT8 quantise/dequantise from the native
tensors' own scale and zero point, error mapping and timing.

Threads: a model may be shared. Calls are serialised by a lock (one backend, one set of input buffers,
one ``invoke`` at a time; they never ran in parallel anyway) and each thread gets its own output
buffers, so a result a thread holds is never overwritten by another thread's call. Measured (timeit,
the 6-feature test MLP on onnxruntime, the 2-core VM under a load average of 12): the lock and the
per-thread lookup cost 1.1 µs of a 65 µs call, under 2 %. To run in parallel, load one model per thread.

Inputs outside the range the model was trained on can be flagged (``range_guard``: see
:mod:`edge.runtime.range_guard`).

Normalisation and quantisation are folded into one affine map per feature computed at load time
(``q = x * a + b``, then round and clip for INT8; ``y = q * c + d`` on the way out), so a call is a few
in-place numpy operations on preallocated buffers. The arrays a call returns are those reused buffers
(read-only views): copy them if you keep them past the next call.

Example::

    model = edge.runtime.load("models/roll_sideslip.edgebundle")
    state = model(features)          # features: (1, 6) or (6,) float array in physical units
    roll_rad, sideslip_rad = state[0]
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from functools import partial
from typing import Any, Sequence

import numpy as np

from edge.bundle import Artifact, Manifest, TensorBinding, TensorSpec
from edge.errors import BundleError, InputError, OperationError
from edge.lifecycle import Closing
from edge.runtime.backends import Backend, NativeTensor
from edge.runtime.range_guard import Guard, InputRange, RangeGuard, RangeStats, check_options, input_range


def _affine(spec: TensorSpec, width: int) -> tuple[np.ndarray, np.ndarray]:
    """(offset, scale) per feature of the last axis; identity when the spec has no normalisation."""
    norm = spec.normalisation
    if norm is None:
        return np.zeros(width, np.float64), np.ones(width, np.float64)
    offset = np.broadcast_to(np.asarray(norm.offset, np.float64), (width,))
    scale = np.broadcast_to(np.asarray(norm.scale, np.float64), (width,))
    return offset.copy(), scale.copy()


def _describe(x: Any) -> str:
    if isinstance(x, np.ndarray):
        return f"array of shape {x.shape} and dtype {x.dtype}"
    return f"{type(x).__name__}"


class _InputPath:
    """Physical-unit input → native buffer, in place.

    Every constant is materialised at the full tensor shape because numpy's ufuncs are several times
    faster on same-shape operands with a positional ``out`` than when broadcasting, and on a 6-feature
    MLP these few microseconds are the whole overhead of the runtime.
    """

    def __init__(self, spec: TensorSpec, native: NativeTensor, buffer: np.ndarray, perm: tuple[int, ...] | None, source: str):
        self.spec = spec
        self.shape = spec.shape
        self.alt_shape = spec.shape[1:] if spec.shape[0] == 1 else None  # a single sample without the batch axis
        expected_native = tuple(spec.shape[p] for p in perm) if perm else spec.shape
        if tuple(native.shape) != expected_native:
            raise BundleError(
                f"{source}: input {spec.name!r}: manifest shape {list(spec.shape)} (perm {perm}) needs native shape "
                f"{list(expected_native)}, but the model's tensor {native.name!r} is {list(native.shape)}"
            )
        # The native buffer seen in the user's layout: writing into this view performs the permutation.
        self.target = buffer.transpose(np.argsort(perm)) if perm else buffer
        offset, scale = _affine(spec, spec.shape[-1])
        self.quantised = native.quantised
        if self.quantised:
            info = np.iinfo(native.dtype)
            self.qmin = np.full(spec.shape, info.min, np.float32)
            self.qmax = np.full(spec.shape, info.max, np.float32)
            a = 1.0 / (scale * native.scale)
            b = -offset * a + native.zero_point
        else:
            a = 1.0 / scale
            b = -offset * a
        self.identity = not self.quantised and spec.normalisation is None
        self.a = np.ascontiguousarray(np.broadcast_to(a.astype(np.float32), spec.shape))
        self.b = np.ascontiguousarray(np.broadcast_to(b.astype(np.float32), spec.shape))
        self.work = np.zeros(spec.shape, np.float32)
        self.guard: Guard | None = None  # set by the model when its range guard is on

    def load(self, x: Any) -> bool:
        """Write ``x`` into the native buffer; returns whether the range guard found it outside its range."""
        if type(x) is not np.ndarray:
            if not isinstance(x, (list, tuple, float, int, np.generic)):
                raise InputError(f"input {self.spec.name!r}: expected a float numpy array of shape {list(self.shape)}, got {_describe(x)}")
            try:
                x = np.asarray(x, dtype=np.float32)
            except (ValueError, TypeError, OverflowError) as exc:  # strings, ragged lists, complex, 10**400
                raise InputError(
                    f"input {self.spec.name!r}: expected numbers in physical units, shape {list(self.shape)}, got a "
                    f"{type(x).__name__} numpy cannot read as float32 ({str(exc)[:120]})") from None
        if x.shape != self.shape:
            if x.shape != self.alt_shape:
                raise InputError(
                    f"input {self.spec.name!r}: expected shape {list(self.shape)}"
                    + (f" (or {list(self.alt_shape)})" if self.alt_shape is not None else "")
                    + f", got {list(x.shape)}"
                    + (f"; features are {list(self.spec.feature_names)}" if self.spec.feature_names else "")
                )
            x = x.reshape(self.shape)
        if x.dtype.kind != "f":
            raise InputError(
                f"input {self.spec.name!r}: expected floats in physical units (float32 or float64), got dtype {x.dtype}; "
                "convert with x.astype(np.float32)"
            )
        work = self.work
        if self.identity:
            np.copyto(work, x, casting="same_kind")
        else:
            _multiply(x, self.a, work)
            _add(work, self.b, work)
        if not _isfinite(_reduce(work, None)):
            raise self._non_finite(x)
        outside = self.guard is not None and self.guard.outside(work)
        if self.quantised:
            _rint(work, work)
            _minimum(work, self.qmax, out=work)  # keyword out: the positional form warns (slowly)
            _maximum(work, self.qmin, out=work)
        self.target[...] = work
        return outside

    def _non_finite(self, x: np.ndarray) -> InputError:
        bad = ~np.isfinite(np.asarray(x, np.float64).reshape(-1, self.shape[-1]))
        if not bad.any():
            return InputError(f"input {self.spec.name!r}: values too large to normalise (overflow); got max |x| = {np.abs(x).max():.3g}")
        cols = sorted(set(np.nonzero(bad)[1].tolist()))
        names = [self.spec.feature_names[c] for c in cols] if self.spec.feature_names else cols
        return InputError(
            f"input {self.spec.name!r}: expected finite values, got {int(bad.sum())} NaN/inf in feature(s) {names}; "
            "check the sensor and drop or hold the sample instead of passing it on"
        )


_multiply, _add, _rint, _minimum, _maximum, _reduce = np.multiply, np.add, np.rint, np.minimum, np.maximum, np.add.reduce
_isfinite = math.isfinite
_perf_counter = time.perf_counter


class _OutputPath:
    """Native output → physical units, into a reused buffer handed out read-only."""

    def __init__(self, spec: TensorSpec, native: NativeTensor, fetch, perm: tuple[int, ...] | None, source: str):
        self.spec = spec
        expected_native = tuple(spec.shape[p] for p in perm) if perm else spec.shape
        if tuple(native.shape) != expected_native:
            raise BundleError(
                f"{source}: output {spec.name!r}: manifest shape {list(spec.shape)} needs native shape "
                f"{list(expected_native)}, but the model's tensor {native.name!r} is {list(native.shape)}"
            )
        self.fetch = fetch  # () -> the native output array, valid until the next invoke
        self.inverse = tuple(np.argsort(perm)) if perm else None
        offset, scale = _affine(spec, spec.shape[-1])
        if native.quantised:
            c = native.scale * scale
            d = offset - native.zero_point * c
        else:
            c, d = scale, offset
        self.identity = not native.quantised and spec.normalisation is None
        self.c = np.ascontiguousarray(np.broadcast_to(c.astype(np.float32), spec.shape))
        self.d = np.ascontiguousarray(np.broadcast_to(d.astype(np.float32), spec.shape))

    def new_buffer(self) -> tuple[np.ndarray, np.ndarray]:
        """A reused output buffer and the read-only view of it that calls return (one per thread)."""
        out = np.zeros(self.spec.shape, np.float32)
        view = out.view()
        view.flags.writeable = False
        return out, view

    def read(self, out: np.ndarray, view: np.ndarray) -> np.ndarray:
        src = self.fetch()
        if self.inverse is not None:
            src = src.transpose(self.inverse)
        out[...] = src  # the int8 -> float32 cast as a plain copy: mixed-type ufunc calls are much slower
        if not self.identity:
            _multiply(out, self.c, out)
            _add(out, self.d, out)
        return view


class _ThreadOutputs(threading.local):
    """Each thread's own output buffers, made on its first call and freed when the thread ends."""

    def __init__(self, paths: Sequence[_OutputPath]):
        self.buffers = [p.new_buffer() for p in paths]


@dataclass(frozen=True)
class Selection:
    """Which artifact and backend were chosen, and why (printed by ``edge bench`` and logged by apps)."""

    backend: str
    artifact: str
    precision: str | None
    reason: str

    def __str__(self) -> str:
        return f"{self.backend} on {self.artifact} ({self.precision or 'native'}): {self.reason}"


class Model(Closing):
    """A loaded model. Call it with float arrays in physical units (positional in manifest order, or by
    name); it returns one float32 array (or a tuple, one per output) in output units. Safe to share
    between threads (module docstring). ``range_guard``/``range_margin``: see
    :mod:`edge.runtime.range_guard`; with the guard on, ``out_of_range`` says whether the last call's
    inputs left their training range and ``range_stats`` counts such calls."""

    def __init__(self, backend: Backend, inputs: Sequence[TensorSpec], outputs: Sequence[TensorSpec],
                 manifest: Manifest | None, artifact: Artifact | None, selection: Selection, source: str,
                 load_time_s: float = 0.0, *, range_guard: str = "off", range_margin: float = 0.1):
        self.backend = backend
        self.manifest = manifest
        self.artifact = artifact
        self.selection = selection
        self.source = source
        self.inputs = tuple(inputs)
        self.outputs = tuple(outputs)
        self.load_time_s = load_time_s
        self.bundle = None  # the verified Bundle it came from (probe samples, manifest); None for bare files
        self.calls = 0
        self.last_latency_s = float("nan")
        in_b = artifact.input_bindings if artifact is not None else ()
        out_b = artifact.output_bindings if artifact is not None else ()
        in_index = _match(self.inputs, backend.inputs, in_b, "input", source)
        out_index = _match(self.outputs, backend.outputs, out_b, "output", source)
        self._in = [_InputPath(s, backend.inputs[j], backend.input_buffers[j], p, source) for s, (j, p) in zip(self.inputs, in_index, strict=True)]
        self._out = [_OutputPath(s, backend.outputs[j], partial(backend.output, j), p, source) for s, (j, p) in zip(self.outputs, out_index, strict=True)]
        self._names = [s.name for s in self.inputs]
        self._single_out = len(self._out) == 1
        self._n_in = len(self._in)
        self._in0 = self._in[0]
        self._out0 = self._out[0]
        self._invoke = backend.invoke
        self._lock = threading.Lock()  # one call at a time (module docstring)
        self._outputs = _ThreadOutputs(self._out)
        self.out_of_range = False
        self._guard = self._make_guard(*check_options(range_guard, range_margin))

    def _make_guard(self, mode: str, margin: float) -> RangeGuard | None:
        if mode == "off":
            return None
        ranges = self.input_ranges
        if not any(ranges.values()):
            raise BundleError(f"{self.source}: range_guard={mode!r} needs the range each input was trained on, and "
                              "this model records none (no training_range, no normalisation); load it with "
                              "range_guard='off' or re-export it with training ranges")
        for path in self._in:
            rng = ranges[path.spec.name]
            path.guard = Guard(path.spec, rng, margin, path.a, path.b) if rng is not None else None
        return RangeGuard(mode, [p.guard for p in self._in if p.guard is not None])

    @property
    def input_ranges(self) -> dict[str, InputRange | None]:
        """Per input, the range its features were trained on (None where nothing records one)."""
        raw = self.manifest.raw.get("inputs") if self.manifest is not None else None
        entries = {e.get("name"): e for e in raw if isinstance(e, dict)} if isinstance(raw, list) else {}
        return {s.name: input_range(s, entries.get(s.name), self.source) for s in self.inputs}

    @property
    def range_stats(self) -> RangeStats | None:
        """The range guard's counters (None when the guard is off)."""
        return self._guard.stats if self._guard is not None else None

    @property
    def rate_hz(self) -> float | None:
        return self.manifest.rate_hz if self.manifest is not None else None

    def __call__(self, *arrays: Any, **named: Any):
        t0 = _perf_counter()
        if named:
            arrays = self._by_name(arrays, named)
        if len(arrays) != self._n_in:
            raise InputError(f"expected {self._n_in} input(s) {self._names}, got {len(arrays)}")
        with self._lock:
            if self.backend is None:
                raise OperationError(f"{self.source}: this model is closed; load it again to run it")
            if self._n_in == 1:
                outside = [self._in0.load(arrays[0])]
            else:
                outside = [path.load(x) for path, x in zip(self._in, arrays, strict=True)]
            if self._guard is not None:
                self.out_of_range = self._guard.after_load([o for o, p in zip(outside, self._in, strict=True)
                                                            if p.guard is not None])
            try:
                self._invoke()
            except Exception as exc:
                raise OperationError(f"{self.source}: {self.selection.backend} invoke failed: {exc}") from exc
            buffers = self._outputs.buffers
            if self._single_out:
                result = self._out0.read(*buffers[0])
            else:
                result = tuple(p.read(*b) for p, b in zip(self._out, buffers, strict=True))
            self.calls += 1
            self.last_latency_s = _perf_counter() - t0
        return result

    def _by_name(self, arrays: tuple, named: dict) -> tuple:
        if arrays:
            raise InputError("pass inputs either all by position or all by name, not both")
        unknown = sorted(set(named) - set(self._names))
        missing = [n for n in self._names if n not in named]
        if unknown or missing:
            raise InputError(f"expected inputs {self._names}, got {sorted(named)} (missing {missing}, unknown {unknown})")
        return tuple(named[n] for n in self._names)

    def close(self) -> None:
        """Release the backend (waits for a call in progress in another thread). Safe to call twice."""
        with self._lock:
            backend, self.backend = self.backend, None
        if backend is not None:
            backend.close()

    def __repr__(self) -> str:
        name = self.manifest.name if self.manifest else self.source
        return f"<edge Model {name!r} {self.selection}>"


def _match(specs: Sequence[TensorSpec], natives: Sequence[NativeTensor], bindings: Sequence[TensorBinding],
           kind: str, source: str) -> list[tuple[int, tuple[int, ...] | None]]:
    """Index of the native tensor (and perm) for each user-facing tensor: by tensor_map, else by name,
    else by position when the counts agree."""
    if len(specs) != len(natives):
        raise BundleError(f"{source}: manifest has {len(specs)} {kind}(s) {[s.name for s in specs]}, the model has "
                          f"{len(natives)} {[n.name for n in natives]}")
    native_names = [n.name for n in natives]
    by_binding = {b.name: b for b in bindings}
    result = []
    for pos, spec in enumerate(specs):
        b = by_binding.get(spec.name)
        wanted = b.tensor if b is not None else spec.name
        if wanted in native_names:
            result.append((native_names.index(wanted), b.perm if b is not None else None))
        elif b is None:
            result.append((pos, None))
        else:
            raise BundleError(f"{source}: tensor_map binds {kind} {spec.name!r} to {wanted!r}, but the model's "
                              f"{kind}s are {native_names}")
    if len({j for j, _ in result}) != len(result):
        raise BundleError(f"{source}: two manifest {kind}s map to the same model tensor: {result}")
    return result


def native_specs(natives: Sequence[NativeTensor]) -> tuple[TensorSpec, ...]:
    """User-facing specs for a bare model file: the native names and shapes, no normalisation."""
    return tuple(TensorSpec(name=n.name, shape=tuple(n.shape), dtype="float32") for n in natives)
