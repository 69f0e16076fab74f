"""Manifest validation: one :class:`BundleError` that lists every problem, each by its field path.

:func:`validate_manifest` turns the parsed ``manifest.json`` into a :class:`~edge.bundle.manifest.Manifest`
(schema version 1, described in :mod:`edge.bundle`); a message reads like
``manifest.inputs[0].shape: expected a non-empty list of positive ints (static shape), got []``.
"""

from __future__ import annotations

import re
from typing import Any, Iterator, Mapping

from edge.bundle.manifest import (
    DTYPES,
    FORMAT_NAME,
    FORMATS,
    MANIFEST_DEPTH_LIMIT,
    MANIFEST_NAME,
    NORMALISATION_KINDS,
    PRECISIONS,
    ROLES,
    SAFE_NAME,
    SCHEMA_VERSION,
    SIGNATURE_NAME,
    TASKS,
    Artifact,
    Manifest,
    Normalisation,
    TensorBinding,
    TensorSpec,
)
from edge.errors import BundleError


class _Problems:
    def __init__(self) -> None:
        self.items: list[str] = []

    def add(self, path: str, expected: str, got: Any) -> None:
        shown = repr(got)
        if len(shown) > 80:
            shown = shown[:77] + "..."
        self.items.append(f"{path}: expected {expected}, got {shown}")

    def raise_if_any(self) -> None:
        if self.items:
            raise BundleError(
                "manifest does not match schema version "
                f"{SCHEMA_VERSION}:\n  " + "\n  ".join(self.items)
                + "\nRebuild the bundle with `edge export`, or fix these fields."
            )


_MISSING = object()
_MAX_DIM = 2**31 - 1  # ONNX and TFLite store dimensions as 32-bit ints


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _finite_float(value: Any) -> float | None:
    """``value`` as a finite float, or None (not a number, a bool, NaN, infinite, or an integer too large
    for a float: JSON allows 400-digit integers)."""
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        return None
    try:
        f = float(value)
    except OverflowError:
        return None
    return f if f == f and abs(f) != float("inf") else None


def _check_depth(data: Any) -> None:
    """Refuse objects nested deeper than :data:`MANIFEST_DEPTH_LIMIT` before anything recurses into them
    (copying, printing, comparing): a walk with its own stack, so the check itself cannot overflow."""
    stack = [(data, 1)]
    while stack:
        value, depth = stack.pop()
        children = value.values() if isinstance(value, dict) else value if isinstance(value, list) else ()
        if children and depth >= MANIFEST_DEPTH_LIMIT:
            raise BundleError(f"manifest: nested deeper than {MANIFEST_DEPTH_LIMIT} levels of objects and lists; "
                              "expected a manifest as `edge export` writes it (under 10)")
        stack.extend((child, depth + 1) for child in children)


def _get(obj: Mapping[str, Any], key: str, path: str, problems: _Problems, kind: type | tuple, expected: str,
         required: bool = True, default: Any = None) -> Any:
    value = obj.get(key, _MISSING)
    if value is _MISSING or value is None:
        if required:
            problems.add(f"{path}.{key}", expected, "missing" if value is _MISSING else None)
        return default
    if isinstance(value, bool) and kind is not bool and bool not in (kind if isinstance(kind, tuple) else (kind,)):
        problems.add(f"{path}.{key}", expected, value)
        return default
    if not isinstance(value, kind):
        problems.add(f"{path}.{key}", expected, value)
        return default
    return value


def _str_list(obj: Mapping[str, Any], key: str, path: str, problems: _Problems,
              length: int | None) -> tuple[str, ...] | None:
    value = obj.get(key)
    if value is None:
        return None
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        problems.add(f"{path}.{key}", "a list of strings", value)
        return None
    if length is not None and len(value) != length:
        problems.add(f"{path}.{key}", f"{length} entries (the size of the last axis)", f"{len(value)} entries")
        return None
    return tuple(value)


def _float_list(value: Any, path: str, problems: _Problems, length: int | None) -> tuple[float, ...] | None:
    if not isinstance(value, list) or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        problems.add(path, "a list of numbers", value)
        return None
    if length is not None and len(value) not in (1, length):
        problems.add(path, f"1 or {length} numbers (per feature of the last axis)", f"{len(value)} numbers")
        return None
    floats = tuple(_finite_float(v) for v in value)
    if None in floats:
        problems.add(path, "finite numbers", value)
        return None
    return floats


def _validate_normalisation(value: Any, path: str, problems: _Problems,
                            width: int | None) -> Normalisation | None:
    if value is None:
        return None
    if not isinstance(value, dict):
        problems.add(path, "an object with kind standard|minmax", value)
        return None
    kind = value.get("kind")
    if kind == "standard":
        mean = _float_list(value.get("mean"), f"{path}.mean", problems, width)
        std = _float_list(value.get("std"), f"{path}.std", problems, width)
        if std is not None and any(s <= 0 for s in std):
            problems.add(f"{path}.std", "positive numbers", list(std))
            return None
        if mean is None or std is None:
            return None
        return Normalisation("standard", mean, std)
    if kind == "minmax":
        lo = _float_list(value.get("min"), f"{path}.min", problems, width)
        hi = _float_list(value.get("max"), f"{path}.max", problems, width)
        if lo is None or hi is None:
            return None
        if len(lo) != len(hi) or any(h <= low for low, h in zip(lo, hi, strict=True)):
            problems.add(f"{path}.max", "max > min for every feature", list(hi))
            return None
        return Normalisation("minmax", lo, tuple(h - low for low, h in zip(lo, hi, strict=True)))
    problems.add(f"{path}.kind", f"one of {NORMALISATION_KINDS}", kind)
    return None


def _validate_tensor(value: Any, path: str, problems: _Problems) -> TensorSpec | None:
    if not isinstance(value, dict):
        problems.add(path, "an object", value)
        return None
    name = _get(value, "name", path, problems, str, "a tensor name")
    shape = _get(value, "shape", path, problems, list, "a list of positive ints (static shape)")
    if shape is not None and (not shape or not all(_is_int(d) and 0 < d <= _MAX_DIM for d in shape)):
        problems.add(f"{path}.shape", f"a non-empty list of positive ints up to {_MAX_DIM} (static shape)", shape)
        shape = None
    dtype = _get(value, "dtype", path, problems, str, f"one of {DTYPES}", required=False, default="float32")
    if dtype not in DTYPES:
        problems.add(f"{path}.dtype", f"one of {DTYPES}", dtype)
    width = shape[-1] if shape else None
    feature_names = _str_list(value, "feature_names", path, problems, width)
    units = _str_list(value, "units", path, problems, None)
    if units is not None and width is not None and len(units) not in (1, width):
        problems.add(f"{path}.units", f"1 or {width} entries", f"{len(units)} entries")
    class_labels = _str_list(value, "class_labels", path, problems, None)
    layout = _get(value, "layout", path, problems, str, "a layout string like NC, NTC, NHWC", required=False)
    if layout is not None and shape is not None and len(layout) != len(shape):
        problems.add(f"{path}.layout", f"{len(shape)} letters (one per axis of shape)", layout)
    normalisation = _validate_normalisation(value.get("normalisation"), f"{path}.normalisation", problems, width)
    description = _get(value, "description", path, problems, str, "a string", required=False)
    if name is None or shape is None:
        return None
    return TensorSpec(name, tuple(shape), dtype, feature_names, units, class_labels, layout, normalisation, description)


def _objects(items: list, path: str, problems: _Problems, expected: str) -> Iterator[tuple[str, dict]]:
    """``(path[i], item)`` for each object of ``items``; anything else is reported as a problem and skipped."""
    for i, item in enumerate(items):
        p = f"{path}[{i}]"
        if isinstance(item, dict):
            yield p, item
        else:
            problems.add(p, expected, item)


def _validate_bindings(value: Any, path: str, problems: _Problems,
                       specs: tuple[TensorSpec, ...]) -> tuple[TensorBinding, ...]:
    if not isinstance(value, list):
        problems.add(path, "a list of {name, tensor, perm}", value)
        return ()
    known = {s.name: s for s in specs}
    out = []
    for p, b in _objects(value, path, problems, "an object {name, tensor, perm}"):
        name = _get(b, "name", p, problems, str, "a manifest tensor name")
        tensor = _get(b, "tensor", p, problems, str, "the artifact's tensor name")
        perm = b.get("perm")
        if name is not None and name not in known:
            problems.add(f"{p}.name", f"one of {sorted(known)}", name)
            continue
        if perm is not None:
            rank = len(known[name].shape) if name in known else None
            if (not isinstance(perm, list) or not all(_is_int(i) for i in perm)
                    or sorted(perm) != list(range(rank or len(perm)))):
                problems.add(f"{p}.perm", f"a permutation of 0..{(rank or 1) - 1}", perm)
                continue
            perm = tuple(perm)
        if name is not None and tensor is not None:
            out.append(TensorBinding(name, tensor, perm))
    return tuple(out)


def _validate_header(data: dict, problems: _Problems) -> tuple[str | None, str | None, str, float | None]:
    """format, schema_version, model {name, version, task}, rate_hz: the model's name, version, task, rate."""
    if data.get("format") != FORMAT_NAME:
        problems.add("manifest.format", repr(FORMAT_NAME), data.get("format", "missing"))
    version = data.get("schema_version")
    if version != SCHEMA_VERSION:
        newer = isinstance(version, int) and version > SCHEMA_VERSION
        hint = " (this bundle is newer than this edge; upgrade edge)" if newer else ""
        problems.add("manifest.schema_version", f"{SCHEMA_VERSION}{hint}", version)
    model = _get(data, "model", "manifest", problems, dict, "an object {name, version, task}", default={})
    name = _get(model, "name", "manifest.model", problems, str, "a model name")
    mversion = _get(model, "version", "manifest.model", problems, str, "a version string")
    task = _get(model, "task", "manifest.model", problems, str, f"one of {TASKS}", required=False,
                default="regression")
    if task not in TASKS:
        problems.add("manifest.model.task", f"one of {TASKS}", task)
    rate = _get(data, "rate_hz", "manifest", problems, (int, float), "a positive rate in Hz", required=False)
    if rate is not None:
        rate = _finite_float(rate)
        if rate is None or not rate > 0:
            problems.add("manifest.rate_hz", "a positive, finite rate in Hz", data["rate_hz"])
            rate = None
    return name, mversion, task, rate


def _validate_tensors(data: dict, key: str, problems: _Problems) -> tuple[TensorSpec, ...]:
    """The ``inputs`` or ``outputs`` list: non-empty, each a valid tensor, names unique."""
    items = _get(data, key, "manifest", problems, list, "a non-empty list of tensors", default=[])
    if key in data and isinstance(data[key], list) and not data[key]:
        problems.add(f"manifest.{key}", "a non-empty list of tensors", [])
    parsed = [_validate_tensor(t, f"manifest.{key}[{i}]", problems) for i, t in enumerate(items)]
    names = [t.name for t in parsed if t]
    if len(set(names)) != len(names):
        problems.add(f"manifest.{key}", "unique tensor names", names)
    return tuple(t for t in parsed if t)


def _validate_artifact(a: dict, p: str, file: str | None, problems: _Problems,
                       specs: dict[str, tuple[TensorSpec, ...]]) -> Artifact | None:
    """One ``artifacts[i]`` entry (its ``file`` already checked): role, format, size, sha256, precision, tensor_map."""
    role = _get(a, "role", p, problems, str, f"one of {ROLES}", required=False, default="model")
    if role not in ROLES:
        problems.add(f"{p}.role", f"one of {ROLES}", role)
    fmt = _get(a, "format", p, problems, str, f"one of {FORMATS}")
    if fmt is not None and fmt not in FORMATS:
        problems.add(f"{p}.format", f"one of {FORMATS}", fmt)
    size = _get(a, "size_bytes", p, problems, int, "the file size in bytes")
    if size is not None and size < 0:
        problems.add(f"{p}.size_bytes", "the file size in bytes (not negative)", size)
        size = None
    sha = _get(a, "sha256", p, problems, str, "a hex sha256")
    if sha is not None and not re.fullmatch(r"[0-9a-f]{64}", sha):
        problems.add(f"{p}.sha256", "64 lowercase hex digits", sha)
    precision = _get(a, "precision", p, problems, str, f"one of {PRECISIONS}", required=(role == "model"))
    if precision is not None and precision not in PRECISIONS:
        problems.add(f"{p}.precision", f"one of {PRECISIONS}", precision)
    in_b: tuple[TensorBinding, ...] = ()
    out_b: tuple[TensorBinding, ...] = ()
    tmap = a.get("tensor_map")
    if role == "model" and tmap is not None:
        if not isinstance(tmap, dict):
            problems.add(f"{p}.tensor_map", "an object {inputs, outputs}", tmap)
        else:
            in_b = _validate_bindings(tmap.get("inputs", []), f"{p}.tensor_map.inputs", problems, specs["inputs"])
            out_b = _validate_bindings(tmap.get("outputs", []), f"{p}.tensor_map.outputs", problems, specs["outputs"])
    if None in (file, fmt, size, sha):
        return None
    return Artifact(file, role, fmt, size, sha, precision, in_b, out_b, a)


def _validate_artifacts(data: dict, problems: _Problems,
                        specs: dict[str, tuple[TensorSpec, ...]]) -> tuple[list[Artifact], set[str | None]]:
    """The ``artifacts`` list; also returns every file name seen (for ``probe.file``)."""
    artifacts_raw = _get(data, "artifacts", "manifest", problems, list, "a list of artifacts", default=[])
    artifacts = []
    seen_files: set[str | None] = set()
    for p, a in _objects(artifacts_raw, "manifest.artifacts", problems, "an object"):
        file = _get(a, "file", p, problems, str, "a plain file name")
        if file is not None and (not SAFE_NAME.match(file) or file in (MANIFEST_NAME, SIGNATURE_NAME)):
            problems.add(f"{p}.file", "a plain file name (letters, digits, _ . -)", file)
            file = None
        if file in seen_files:
            problems.add(f"{p}.file", "a file listed once", file)
        seen_files.add(file)
        artifact = _validate_artifact(a, p, file, problems, specs)
        if artifact is not None:
            artifacts.append(artifact)
    if not any(a.role == "model" for a in artifacts) and not problems.items:
        problems.add("manifest.artifacts", "at least one artifact with role 'model'", [a.file for a in artifacts])
    return artifacts, seen_files


def validate_manifest(data: Any) -> Manifest:
    """The :class:`Manifest` of ``data`` (parsed manifest.json); raises one :class:`BundleError` naming
    every field that does not match the schema."""
    problems = _Problems()
    if not isinstance(data, dict):
        raise BundleError(f"manifest: expected a JSON object, got {type(data).__name__}")
    _check_depth(data)
    name, mversion, task, rate_hz = _validate_header(data, problems)
    specs = {key: _validate_tensors(data, key, problems) for key in ("inputs", "outputs")}
    for i, spec in enumerate(specs["outputs"]):
        if task == "classification" and spec.class_labels is None:
            problems.add(f"manifest.outputs[{i}].class_labels", "class labels for a classification model", None)
    artifacts, seen_files = _validate_artifacts(data, problems, specs)
    probe = data.get("probe")
    if probe is not None:
        pf = probe.get("file") if isinstance(probe, dict) else None
        if not isinstance(pf, str) or pf not in seen_files:
            problems.add("manifest.probe.file", f"one of the listed artifacts {sorted(f for f in seen_files if f)}", pf)
    for key in ("parity", "training", "provenance"):
        if data.get(key) is not None and not isinstance(data[key], dict):
            problems.add(f"manifest.{key}", "an object", data[key])
    problems.raise_if_any()
    return Manifest(name, mversion, task, rate_hz, specs["inputs"], specs["outputs"], tuple(artifacts), data)
