"""What is exported: the user-facing inputs/outputs (manifest form), the module's own layouts, gates.

The spec is the manifest's own ``model``/``rate_hz``/``inputs``/``outputs`` sections (see
:mod:`edge.bundle`), plus export-only keys that never reach the bundle:

- ``inputs[i].module_layout`` — the axis order the torch module takes (default: ``NCHW`` for an
  ``NHWC`` image, otherwise the user-facing layout).

Example (JSON file or dict)::

    {"model": {"name": "roll_sideslip", "version": "1.0.0", "task": "regression"},
     "rate_hz": 50,
     "inputs": [{"name": "features", "shape": [1, 6], "layout": "NC",
                 "feature_names": ["ax_mps2", "ay_mps2", "roll_rate_radps", "yaw_rate_radps", "steer_rad", "vx_mps"],
                 "normalisation": {"kind": "standard", "mean": [0, 0, 0, 0, 0, 15], "std": [1, 1, 0.1, 0.1, 0.05, 5]}}],
     "outputs": [{"name": "state", "shape": [1, 2], "feature_names": ["roll_rad", "sideslip_rad"],
                  "units": ["rad", "rad"]}]}
"""

from __future__ import annotations

import copy
import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from edge.bundle import Manifest, Normalisation
from edge.errors import BundleError
from export.errors import SpecError

_TENSOR_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_]{0,63}$")
_DEFAULT_LAYOUT = {1: "C", 2: "NC", 3: "NTC", 4: "NHWC"}
_EXPORT_ONLY_KEYS = ("module_layout",)


@dataclass(frozen=True)
class TensorPlan:
    """One user-facing tensor and how the module sees it."""

    name: str
    shape: tuple[int, ...]  # user-facing, batch first
    layout: str  # user-facing axis letters
    module_layout: str  # the torch module's axis letters
    normalisation: Normalisation | None
    feature_names: tuple[str, ...] | None = None
    class_labels: tuple[str, ...] | None = None

    @property
    def module_perm(self) -> tuple[int, ...] | None:
        """Axis permutation user-facing -> module (``np.transpose(x, perm)``), None when identical."""
        return layout_perm(self.layout, self.module_layout)

    @property
    def module_shape(self) -> tuple[int, ...]:
        perm = self.module_perm
        return self.shape if perm is None else tuple(self.shape[p] for p in perm)

    @property
    def sample_shape(self) -> tuple[int, ...]:
        return self.shape[1:]

    def column_names(self) -> list[str]:
        """Names of the last axis' entries for reports (feature names, class labels or indices)."""
        if self.feature_names:
            return list(self.feature_names)
        if self.class_labels:
            return list(self.class_labels)
        return [str(i) for i in range(self.shape[-1])]


def layout_perm(src: str, dst: str) -> tuple[int, ...] | None:
    """Permutation taking axes in ``src`` order to ``dst`` order, None when they are equal."""
    if src == dst:
        return None
    return tuple(src.index(letter) for letter in dst)


def channels_last(layout: str) -> str:
    """The layout onnx2tf gives a rank-4 channels-first tensor: ``NCHW`` -> ``NHWC``."""
    if "C" not in layout or layout.endswith("C"):
        return layout
    return layout.replace("C", "") + "C"


def normalise(x: np.ndarray, norm: Normalisation | None) -> np.ndarray:
    """Physical units -> model units along the last axis."""
    if norm is None:
        return np.asarray(x, dtype=np.float32)
    return ((np.asarray(x, dtype=np.float64) - np.asarray(norm.offset)) / np.asarray(norm.scale)).astype(np.float32)


def denormalise(y: np.ndarray, norm: Normalisation | None) -> np.ndarray:
    """Model units -> physical units along the last axis."""
    if norm is None:
        return np.asarray(y, dtype=np.float32)
    return (np.asarray(y, dtype=np.float64) * np.asarray(norm.scale) + np.asarray(norm.offset)).astype(np.float32)


@dataclass(frozen=True)
class ExportSpec:
    """A validated export spec. ``manifest_part`` holds the manifest sections it contributes."""

    name: str
    version: str
    task: str
    inputs: tuple[TensorPlan, ...]
    outputs: tuple[TensorPlan, ...]
    manifest_part: Mapping[str, Any] = field(repr=False)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "ExportSpec":
        return _parse_spec(data)

    @classmethod
    def from_file(cls, path: str | os.PathLike) -> "ExportSpec":
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise SpecError(f"spec file {path} does not exist") from None
        except ValueError as exc:
            raise SpecError(f"spec file {path} is not valid JSON ({exc})") from exc
        return _parse_spec(data)

    @property
    def is_classification(self) -> bool:
        return self.task == "classification"

    def input(self, name: str) -> TensorPlan:
        for t in self.inputs:
            if t.name == name:
                return t
        raise SpecError(f"no input named {name!r}; inputs are {[t.name for t in self.inputs]}")


def _parse_spec(data: Any) -> ExportSpec:
    if not isinstance(data, Mapping):
        raise SpecError(f"spec: expected an object with model, inputs, outputs; got {type(data).__name__}")
    data = copy.deepcopy(dict(data))
    problems: list[str] = []
    module_layouts: dict[str, str | None] = {}
    for key in ("inputs", "outputs"):
        tensors = data.get(key)
        if not isinstance(tensors, list) or not tensors:
            raise SpecError(f"spec.{key}: expected a non-empty list of tensors, got {tensors!r}")
        for i, t in enumerate(tensors):
            if not isinstance(t, dict):
                continue
            name = t.get("name")
            if not isinstance(name, str) or not _TENSOR_NAME.match(name):
                problems.append(f"spec.{key}[{i}].name: expected a plain identifier (letters, digits, _; "
                                f"it becomes the ONNX and TFLite tensor name), got {name!r}")
            shape = t.get("shape")
            if not isinstance(shape, list) or not shape or not all(isinstance(d, int) and not isinstance(d, bool) and d > 0 for d in shape):
                problems.append(f"spec.{key}[{i}].shape: dynamic or missing shape {shape!r}; every axis needs a "
                                f"fixed positive size (batch first, e.g. [1, 20, 29]), as the device graph is static")
                continue
            if shape[0] != 1:
                problems.append(f"spec.{key}[{i}].shape: batch axis must be 1 (the device runs one sample per call), got {shape}")
            if not 2 <= len(shape) <= 4:
                problems.append(f"spec.{key}[{i}].shape: rank {len(shape)} is not supported; use 2-D (NC), 3-D (NTC) or 4-D (NHWC)")
            t.setdefault("layout", _DEFAULT_LAYOUT.get(len(shape)))
            t.setdefault("dtype", "float32")
            if t["dtype"] != "float32":
                problems.append(f"spec.{key}[{i}].dtype: the exported model takes and returns float32 in physical units, got {t['dtype']!r}")
            if key == "inputs":
                ml = t.pop("module_layout", None)
                if ml is None:
                    ml = "NCHW" if t["layout"] == "NHWC" else t["layout"]
                layout = t["layout"]
                if not isinstance(ml, str) or sorted(ml) != sorted(layout or ""):
                    problems.append(f"spec.inputs[{i}].module_layout: expected a reordering of {layout!r}, got {ml!r}")
                    ml = layout
                elif ml[0] != "N" or layout[0] != "N":
                    problems.append(f"spec.inputs[{i}]: batch axis N must come first in layout and module_layout, got {layout!r}/{ml!r}")
                module_layouts[name] = ml
            else:
                for k in _EXPORT_ONLY_KEYS:
                    t.pop(k, None)
    if problems:
        raise SpecError("export spec is not exportable:\n  " + "\n  ".join(problems))
    probe = dict(data)
    probe["format"] = "edge-bundle"
    probe["schema_version"] = 1
    probe["artifacts"] = [{"file": "model.onnx", "role": "model", "format": "onnx", "precision": "fp32",
                           "size_bytes": 0, "sha256": "0" * 64}]
    try:
        manifest = Manifest.from_dict(probe)
    except BundleError as exc:
        raise SpecError(f"export spec does not make a valid manifest: {exc}") from exc

    def plans(specs, with_module: bool) -> tuple[TensorPlan, ...]:
        return tuple(
            TensorPlan(s.name, tuple(s.shape), s.layout, module_layouts.get(s.name, s.layout) if with_module else s.layout,
                       s.normalisation, s.feature_names, s.class_labels)
            for s in specs
        )

    part = {k: data[k] for k in ("model", "rate_hz", "inputs", "outputs", "training") if k in data}
    return ExportSpec(manifest.name, manifest.version, manifest.task, plans(manifest.inputs, True),
                      plans(manifest.outputs, False), part)


@dataclass
class Gates:
    """Parity gates per artifact, measured on the evaluation set against the torch module.

    Regression, relative to each output's scale (its normalisation std, or max − min for minmax;
    without normalisation, the std of the torch outputs on the evaluation set), unless an absolute
    gate in output units is given for that output column
    (``rmse_abs`` / ``max_abs`` keyed ``"<output>"`` or ``"<output>.<feature>"``).
    Classification: argmax agreement with torch and the macro-F1 drop.
    """

    int8_rmse_rel: float = 0.05
    int8_max_abs_rel: float = 0.5
    fp32_rmse_rel: float = 1e-3
    fp32_max_abs_rel: float = 1e-2
    rmse_abs: dict[str, float] = field(default_factory=dict)
    max_abs: dict[str, float] = field(default_factory=dict)
    int8_min_agreement: float = 0.95
    fp32_min_agreement: float = 0.995
    max_f1_drop: float = 0.03

    def to_dict(self) -> dict[str, Any]:
        return {k: (dict(v) if isinstance(v, dict) else v) for k, v in self.__dict__.items()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any] | None) -> "Gates":
        gates = cls()
        for key, value in (data or {}).items():
            if not hasattr(gates, key):
                raise SpecError(f"unknown gate {key!r}; known gates are {sorted(gates.__dict__)}")
            setattr(gates, key, dict(value) if isinstance(value, Mapping) else float(value))
        return gates
