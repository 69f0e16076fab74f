"""The bundle's manifest as data: the format's names and limits, and the validated manifest's classes.

:class:`Manifest` is what :mod:`edge.bundle.schema` builds from ``manifest.json`` (the field-by-field
checks live there); the runtime, the exporter and the reader share these frozen classes.
"""

from __future__ import annotations

import array
import copy
import hashlib
import itertools
import re
from dataclasses import dataclass, field
from typing import Any, Mapping

from edge.errors import BundleError

FORMAT_NAME = "edge-bundle"
SCHEMA_VERSION = 1
MANIFEST_NAME = "manifest.json"
SIGNATURE_NAME = "manifest.sig"
BUNDLE_SUFFIX = ".edgebundle"

# Limits the reader enforces from the tar headers, before any member's data is read. A bundle is held in
# memory while it is checked, so the whole file is capped too: with sparse members refused (the only way
# a tar's members can expand beyond the file), that bounds everything the reader allocates.
DEFAULT_MEMBER_LIMIT_BYTES = 256 * 1024 * 1024  # one file of the bundle
DEFAULT_TOTAL_LIMIT_BYTES = 512 * 1024 * 1024  # the bundle file (shipped bundles: 0.1-5 MB)
MANIFEST_LIMIT_BYTES = 4 * 1024 * 1024
SIGNATURE_LIMIT_BYTES = 64 * 1024  # manifest.sig is a ~200-byte JSON object
MEMBER_COUNT_LIMIT = 256  # members of one bundle (shipped bundles: 7-9)
MANIFEST_DEPTH_LIMIT = 64  # nesting of manifest.json's objects and lists (shipped manifests: 6)
SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,127}$")  # a member / artifact file name: flat, plain

TASKS = ("regression", "classification", "detection", "other")
DTYPES = ("float32", "float16", "int8", "uint8", "int16", "int32", "int64", "bool")
ROLES = ("model", "probe", "log", "data")
FORMATS = ("onnx", "tflite", "npz", "json", "text")
PRECISIONS = ("fp32", "fp16", "int8", "int16x8", "mixed")
NORMALISATION_KINDS = ("standard", "minmax")


_JSON_STRING = re.compile(rb'"[^"\\]*(?:\\.[^"\\]*)*"')
_BRACKET_STEPS = bytes.maketrans(b"[{]}", b"\x01\x01\xff\xff")  # as signed bytes: +1 opens, -1 closes
_NOT_BRACKETS = bytes(sorted(set(range(256)) - set(b"[]{}")))


def json_depth_exceeds(text: bytes, limit: int) -> bool:
    """Whether JSON ``text`` nests objects and lists deeper than ``limit`` (brackets inside strings do not
    count). json.loads recurses on the C stack: under a raised recursion limit (onnx2tf, imported by the
    exporter, sets it to 2**31 - 1) a deep document crashes the process instead of raising RecursionError.
    Linear and in C but for the running sum: a 4 MiB manifest takes well under a second."""
    steps = array.array("b", _JSON_STRING.sub(b"", text).translate(_BRACKET_STEPS, _NOT_BRACKETS))
    return max(itertools.accumulate(steps), default=0) > limit


def sha256_hex(data: bytes) -> str:
    """The digest the manifest records for each file (64 lowercase hex digits)."""
    return hashlib.sha256(data).hexdigest()


@dataclass(frozen=True)
class Normalisation:
    """Per-feature affine scaling along the last axis. ``kind`` is ``standard`` or ``minmax``."""

    kind: str
    offset: tuple[float, ...]  # mean (standard) or min (minmax)
    scale: tuple[float, ...]  # std (standard) or max - min (minmax)

    def to_dict(self) -> dict[str, Any]:
        if self.kind == "standard":
            return {"kind": "standard", "mean": list(self.offset), "std": list(self.scale)}
        return {
            "kind": "minmax",
            "min": list(self.offset),
            "max": [o + s for o, s in zip(self.offset, self.scale, strict=True)],
        }


@dataclass(frozen=True)
class TensorSpec:
    """A user-facing model input or output, in physical units."""

    name: str
    shape: tuple[int, ...]
    dtype: str = "float32"
    feature_names: tuple[str, ...] | None = None
    units: tuple[str, ...] | None = None
    class_labels: tuple[str, ...] | None = None
    layout: str | None = None
    normalisation: Normalisation | None = None
    description: str | None = None


@dataclass(frozen=True)
class TensorBinding:
    """How one user-facing tensor maps onto an artifact's tensor."""

    name: str
    tensor: str
    perm: tuple[int, ...] | None = None


@dataclass(frozen=True)
class Artifact:
    """One file of the bundle, as the manifest records it."""

    file: str
    role: str
    format: str
    size_bytes: int
    sha256: str
    precision: str | None = None
    input_bindings: tuple[TensorBinding, ...] = ()
    output_bindings: tuple[TensorBinding, ...] = ()
    raw: Mapping[str, Any] = field(default_factory=dict, compare=False, repr=False)


@dataclass(frozen=True)
class Manifest:
    """A validated manifest. ``raw`` is the dict it came from (parity, training, provenance...)."""

    name: str
    version: str
    task: str
    rate_hz: float | None
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]
    artifacts: tuple[Artifact, ...]
    raw: Mapping[str, Any] = field(compare=False, repr=False)

    @property
    def models(self) -> tuple[Artifact, ...]:
        return tuple(a for a in self.artifacts if a.role == "model")

    def artifact(self, file: str) -> Artifact:
        for a in self.artifacts:
            if a.file == file:
                return a
        raise BundleError(f"bundle has no artifact {file!r}; it has {[a.file for a in self.artifacts]}")

    @property
    def probe_file(self) -> str | None:
        probe = self.raw.get("probe")
        return probe.get("file") if isinstance(probe, dict) else None

    def to_dict(self) -> dict[str, Any]:
        return copy.deepcopy(dict(self.raw))

    @classmethod
    def from_dict(cls, data: Any) -> "Manifest":
        from edge.bundle.schema import validate_manifest  # the schema builds this class: import it late

        return validate_manifest(data)
