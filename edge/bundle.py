"""The edge bundle: one file that carries a model to a device.

A bundle is an uncompressed POSIX tar holding ``manifest.json``, the files it lists (``model.onnx``,
``model_int8.onnx``, ``model_int8.tflite``, optionally ``model_fp32.tflite``,
``model_int8_edgetpu.tflite``, ``probe.npz``, logs) and optionally ``manifest.sig``, an Ed25519
signature over the exact bytes of ``manifest.json``. Because the manifest records the size and sha256 of
every file, signing the manifest signs the whole bundle.

Reading never extracts to disk and never unpickles: members are read into memory after checking that
each is a regular file with a flat, plain name, appears once, and is under a size limit; then every
file's size and sha256 are checked against the manifest before anything uses it.

Manifest (schema version 1), validated on load with errors that name the field::

    {
      "format": "edge-bundle", "schema_version": 1,
      "model": {"name": "roll_sideslip", "version": "1.0.0", "task": "regression", "description": "..."},
      "rate_hz": 50.0,
      "inputs": [{"name": "features", "shape": [1, 6], "dtype": "float32",
                  "feature_names": ["ax_mps2", ...], "units": ["m/s^2", ...], "layout": "NC",
                  "normalisation": {"kind": "standard", "mean": [...], "std": [...]}}],
      "outputs": [{"name": "state", "shape": [1, 2], "dtype": "float32",
                   "feature_names": ["roll_rad", "sideslip_rad"], "units": ["rad", "rad"],
                   "normalisation": {"kind": "standard", "mean": [...], "std": [...]}}],
      "artifacts": [{"file": "model_int8.tflite", "role": "model", "format": "tflite",
                     "precision": "int8", "size_bytes": 12345, "sha256": "...",
                     "tensor_map": {"inputs": [{"name": "features", "tensor": "serving_default_features:0",
                                                "perm": null}],
                                    "outputs": [{"name": "state", "tensor": "PartitionedCall:0", "perm": null}]},
                     "ops": {"FULLY_CONNECTED": 6}, "macs": 38000, "parity": {...}}],
      "parity": {...}, "training": {...}, "provenance": {"command": "...", "git_revision": "...", ...},
      "probe": {"file": "probe.npz"}
    }

Normalisation applies along the last axis (features, or channels of an NHWC image): ``standard`` is
``(x - mean) / std``, ``minmax`` is ``(x - min) / (max - min)``; on outputs it is inverted. A
``tensor_map`` ties the manifest's user-facing inputs/outputs to an artifact's own tensor names and
gives ``perm``, the axis permutation from the user-facing layout to the artifact's (e.g. an NHWC image
fed to an NCHW ONNX model uses ``[0, 3, 1, 2]``).

Example::

    write_bundle("m.edgebundle", manifest_dict, {"model.onnx": onnx_bytes}, signing_key=key)
    bundle = read_bundle("m.edgebundle", trusted_keys=[public_key_bytes])
    onnx_bytes = bundle.file("model.onnx")
"""

from __future__ import annotations

import base64
import copy
import hashlib
import io
import json
import os
import re
import tarfile
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping

from edge.errors import BundleError, IntegrityError, SignatureError, missing_extra

FORMAT_NAME = "edge-bundle"
SCHEMA_VERSION = 1
MANIFEST_NAME = "manifest.json"
SIGNATURE_NAME = "manifest.sig"
BUNDLE_SUFFIX = ".edgebundle"

DEFAULT_MEMBER_LIMIT_BYTES = 256 * 1024 * 1024
MANIFEST_LIMIT_BYTES = 4 * 1024 * 1024
_SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,127}$")

TASKS = ("regression", "classification", "detection", "other")
DTYPES = ("float32", "float16", "int8", "uint8", "int16", "int32", "int64", "bool")
ROLES = ("model", "probe", "log", "data")
FORMATS = ("onnx", "tflite", "npz", "json", "text")
PRECISIONS = ("fp32", "fp16", "int8", "int16x8", "mixed")
NORMALISATION_KINDS = ("standard", "minmax")


# --------------------------------------------------------------------------------------------------
# Manifest model
# --------------------------------------------------------------------------------------------------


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
            "max": [o + s for o, s in zip(self.offset, self.scale)],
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
        return _validate_manifest(data)


# --------------------------------------------------------------------------------------------------
# Validation: one error listing every problem, each by field path
# --------------------------------------------------------------------------------------------------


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


def _str_list(obj: Mapping[str, Any], key: str, path: str, problems: _Problems, length: int | None) -> tuple[str, ...] | None:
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
    floats = tuple(float(v) for v in value)
    if not all(v == v and abs(v) != float("inf") for v in floats):
        problems.add(path, "finite numbers", value)
        return None
    return floats


def _validate_normalisation(value: Any, path: str, problems: _Problems, width: int | None) -> Normalisation | None:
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
        if len(lo) != len(hi) or any(h <= l for l, h in zip(lo, hi)):
            problems.add(f"{path}.max", "max > min for every feature", list(hi))
            return None
        return Normalisation("minmax", lo, tuple(h - l for l, h in zip(lo, hi)))
    problems.add(f"{path}.kind", f"one of {NORMALISATION_KINDS}", kind)
    return None


def _validate_tensor(value: Any, path: str, problems: _Problems) -> TensorSpec | None:
    if not isinstance(value, dict):
        problems.add(path, "an object", value)
        return None
    name = _get(value, "name", path, problems, str, "a tensor name")
    shape = _get(value, "shape", path, problems, list, "a list of positive ints (static shape)")
    if shape is not None and (not shape or not all(isinstance(d, int) and not isinstance(d, bool) and d > 0 for d in shape)):
        problems.add(f"{path}.shape", "a non-empty list of positive ints (static shape)", shape)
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


def _validate_bindings(value: Any, path: str, problems: _Problems, specs: tuple[TensorSpec, ...]) -> tuple[TensorBinding, ...]:
    if not isinstance(value, list):
        problems.add(path, "a list of {name, tensor, perm}", value)
        return ()
    known = {s.name: s for s in specs}
    out = []
    for i, b in enumerate(value):
        p = f"{path}[{i}]"
        if not isinstance(b, dict):
            problems.add(p, "an object {name, tensor, perm}", b)
            continue
        name = _get(b, "name", p, problems, str, "a manifest tensor name")
        tensor = _get(b, "tensor", p, problems, str, "the artifact's tensor name")
        perm = b.get("perm")
        if name is not None and name not in known:
            problems.add(f"{p}.name", f"one of {sorted(known)}", name)
            continue
        if perm is not None:
            rank = len(known[name].shape) if name in known else None
            if not isinstance(perm, list) or sorted(perm) != list(range(rank or len(perm))):
                problems.add(f"{p}.perm", f"a permutation of 0..{(rank or 1) - 1}", perm)
                continue
            perm = tuple(perm)
        if name is not None and tensor is not None:
            out.append(TensorBinding(name, tensor, perm))
    return tuple(out)


def _validate_manifest(data: Any) -> Manifest:
    problems = _Problems()
    if not isinstance(data, dict):
        raise BundleError(f"manifest: expected a JSON object, got {type(data).__name__}")
    if data.get("format") != FORMAT_NAME:
        problems.add("manifest.format", repr(FORMAT_NAME), data.get("format", "missing"))
    version = data.get("schema_version")
    if version != SCHEMA_VERSION:
        hint = " (this bundle is newer than this edge; upgrade edge)" if isinstance(version, int) and version > SCHEMA_VERSION else ""
        problems.add("manifest.schema_version", f"{SCHEMA_VERSION}{hint}", version)
    model = _get(data, "model", "manifest", problems, dict, "an object {name, version, task}", default={})
    name = _get(model, "name", "manifest.model", problems, str, "a model name")
    mversion = _get(model, "version", "manifest.model", problems, str, "a version string")
    task = _get(model, "task", "manifest.model", problems, str, f"one of {TASKS}", required=False, default="regression")
    if task not in TASKS:
        problems.add("manifest.model.task", f"one of {TASKS}", task)
    rate = _get(data, "rate_hz", "manifest", problems, (int, float), "a positive rate in Hz", required=False)
    if rate is not None and not rate > 0:
        problems.add("manifest.rate_hz", "a positive rate in Hz", rate)
    specs: dict[str, tuple[TensorSpec, ...]] = {}
    for key in ("inputs", "outputs"):
        items = _get(data, key, "manifest", problems, list, "a non-empty list of tensors", default=[])
        if key in data and isinstance(data[key], list) and not data[key]:
            problems.add(f"manifest.{key}", "a non-empty list of tensors", [])
        parsed = [_validate_tensor(t, f"manifest.{key}[{i}]", problems) for i, t in enumerate(items)]
        names = [t.name for t in parsed if t]
        if len(set(names)) != len(names):
            problems.add(f"manifest.{key}", "unique tensor names", names)
        specs[key] = tuple(t for t in parsed if t)
    for i, spec in enumerate(specs["outputs"]):
        if task == "classification" and spec.class_labels is None:
            problems.add(f"manifest.outputs[{i}].class_labels", "class labels for a classification model", None)
    artifacts_raw = _get(data, "artifacts", "manifest", problems, list, "a list of artifacts", default=[])
    artifacts = []
    seen_files = set()
    for i, a in enumerate(artifacts_raw):
        p = f"manifest.artifacts[{i}]"
        if not isinstance(a, dict):
            problems.add(p, "an object", a)
            continue
        file = _get(a, "file", p, problems, str, "a plain file name")
        if file is not None and (not _SAFE_NAME.match(file) or file in (MANIFEST_NAME, SIGNATURE_NAME)):
            problems.add(f"{p}.file", "a plain file name (letters, digits, _ . -)", file)
            file = None
        if file in seen_files:
            problems.add(f"{p}.file", "a file listed once", file)
        seen_files.add(file)
        role = _get(a, "role", p, problems, str, f"one of {ROLES}", required=False, default="model")
        if role not in ROLES:
            problems.add(f"{p}.role", f"one of {ROLES}", role)
        fmt = _get(a, "format", p, problems, str, f"one of {FORMATS}")
        if fmt is not None and fmt not in FORMATS:
            problems.add(f"{p}.format", f"one of {FORMATS}", fmt)
        size = _get(a, "size_bytes", p, problems, int, "the file size in bytes")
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
        if None not in (file, fmt, size, sha):
            artifacts.append(Artifact(file, role, fmt, size, sha, precision, in_b, out_b, a))
    if not any(a.role == "model" for a in artifacts) and not problems.items:
        problems.add("manifest.artifacts", "at least one artifact with role 'model'", [a.file for a in artifacts])
    probe = data.get("probe")
    if probe is not None:
        pf = probe.get("file") if isinstance(probe, dict) else None
        if pf not in seen_files:
            problems.add("manifest.probe.file", f"one of the listed artifacts {sorted(f for f in seen_files if f)}", pf)
    for key in ("parity", "training", "provenance"):
        if data.get(key) is not None and not isinstance(data[key], dict):
            problems.add(f"manifest.{key}", "an object", data[key])
    problems.raise_if_any()
    return Manifest(name, mversion, task, float(rate) if rate is not None else None, specs["inputs"],
                    specs["outputs"], tuple(artifacts), data)


# --------------------------------------------------------------------------------------------------
# Signing
# --------------------------------------------------------------------------------------------------


def _ed25519():
    try:
        from cryptography.exceptions import InvalidSignature
        from cryptography.hazmat.primitives.asymmetric import ed25519
        from cryptography.hazmat.primitives import serialization
    except ImportError as exc:  # pragma: no cover - exercised only without the extra
        raise missing_extra("Bundle signing (the cryptography package)", "signing", exc) from exc
    return ed25519, serialization, InvalidSignature


def generate_signing_key(private_path: str | os.PathLike, public_path: str | os.PathLike) -> None:
    """Write a new Ed25519 key pair: PEM private key (mode 0600) and raw-hex public key."""
    ed25519, serialization, _ = _ed25519()
    key = ed25519.Ed25519PrivateKey.generate()
    pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    fd = os.open(os.fspath(private_path), os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as fh:
        fh.write(pem)
    Path(public_path).write_text(public_key_hex(key) + "\n")


def load_signing_key(path_or_pem: str | os.PathLike | bytes):
    """Load an Ed25519 private key from a PEM file (or PEM bytes)."""
    ed25519, serialization, _ = _ed25519()
    pem = path_or_pem if isinstance(path_or_pem, bytes) else Path(path_or_pem).read_bytes()
    key = serialization.load_pem_private_key(pem, password=None)
    if not isinstance(key, ed25519.Ed25519PrivateKey):
        raise SignatureError(f"signing key: expected an Ed25519 private key, got {type(key).__name__}")
    return key


def public_key_hex(private_key) -> str:
    _, serialization, _ = _ed25519()
    raw = private_key.public_key().public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return raw.hex()


def key_id(public_raw: bytes) -> str:
    """Short identifier of a public key: the first 16 hex digits of its sha256."""
    return hashlib.sha256(public_raw).hexdigest()[:16]


def load_trusted_keys(items: Iterable[str | bytes | os.PathLike]) -> list[bytes]:
    """Normalise trusted public keys given as raw 32 bytes, 64-char hex strings, or files holding hex."""
    keys = []
    for item in items:
        if isinstance(item, bytes) and len(item) == 32:
            keys.append(item)
            continue
        text = item.decode() if isinstance(item, bytes) else os.fspath(item)
        if not re.fullmatch(r"[0-9a-fA-F]{64}", text.strip()):
            text = Path(text).read_text()
        text = text.strip()
        if not re.fullmatch(r"[0-9a-fA-F]{64}", text):
            raise SignatureError(f"trusted key: expected 64 hex digits (an Ed25519 public key), got {text[:20]!r}...")
        keys.append(bytes.fromhex(text))
    return keys


def _sign(manifest_bytes: bytes, private_key) -> bytes:
    _, serialization, _ = _ed25519()
    public_raw = private_key.public_key().public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    sig = {
        "algorithm": "ed25519",
        "key_id": key_id(public_raw),
        "signature": base64.b64encode(private_key.sign(manifest_bytes)).decode(),
    }
    return json.dumps(sig, indent=1).encode()


def _verify(manifest_bytes: bytes, sig_bytes: bytes | None, trusted_keys: list[bytes], source: str) -> str:
    if sig_bytes is None:
        raise SignatureError(
            f"{source}: bundle is unsigned, but this device requires a signature from one of "
            f"{len(trusted_keys)} trusted key(s); sign it with `edge export --sign KEY` or remove the requirement"
        )
    try:
        sig = json.loads(sig_bytes)
        signature = base64.b64decode(sig["signature"], validate=True)
        algorithm = sig["algorithm"]
    except (ValueError, KeyError, TypeError) as exc:
        raise SignatureError(f"{source}: {SIGNATURE_NAME} is malformed ({exc})") from exc
    if algorithm != "ed25519":
        raise SignatureError(f"{source}: expected an ed25519 signature, got {algorithm!r}")
    ed25519, _, InvalidSignature = _ed25519()
    for raw in trusted_keys:
        try:
            ed25519.Ed25519PublicKey.from_public_bytes(raw).verify(signature, manifest_bytes)
            return key_id(raw)
        except InvalidSignature:
            continue
    raise SignatureError(
        f"{source}: signature (key id {sig.get('key_id')!r}) does not verify against any trusted key "
        f"{[key_id(k) for k in trusted_keys]}; the bundle was altered or signed with another key"
    )


# --------------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------------


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def write_bundle(
    path: str | os.PathLike,
    manifest: Mapping[str, Any],
    files: Mapping[str, bytes | str | os.PathLike],
    signing_key=None,
) -> Path:
    """Write a bundle atomically (temporary file, fsync, rename) and return its path.

    ``manifest`` is the manifest dict; its ``artifacts`` entries need ``file``, ``role``, ``format``
    and (for models) ``precision`` and ``tensor_map``: ``size_bytes`` and ``sha256`` are filled in from
    ``files`` (name -> bytes or a path). Every file must be listed as an artifact and vice versa.
    ``format``/``schema_version`` are set here. The result is validated before anything is written.
    """
    contents = {name: (data if isinstance(data, bytes) else Path(data).read_bytes()) for name, data in files.items()}
    data = copy.deepcopy(dict(manifest))
    data["format"] = FORMAT_NAME
    data["schema_version"] = SCHEMA_VERSION
    listed = []
    for art in data.get("artifacts", []):
        name = art.get("file")
        listed.append(name)
        if name not in contents:
            raise BundleError(f"manifest lists artifact {name!r} but no file was given for it; given: {sorted(contents)}")
        art["size_bytes"] = len(contents[name])
        art["sha256"] = sha256_hex(contents[name])
    unlisted = sorted(set(contents) - set(listed))
    if unlisted:
        raise BundleError(f"files {unlisted} are not listed in manifest.artifacts; list every file the bundle carries")
    _validate_manifest(data)
    manifest_bytes = json.dumps(data, indent=2, sort_keys=False).encode() + b"\n"
    members = [(MANIFEST_NAME, manifest_bytes)]
    if signing_key is not None:
        members.append((SIGNATURE_NAME, _sign(manifest_bytes, signing_key)))
    members += [(name, contents[name]) for name in listed]

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            with tarfile.open(fileobj=fh, mode="w", format=tarfile.PAX_FORMAT) as tar:
                for name, blob in members:
                    info = tarfile.TarInfo(name)
                    info.size = len(blob)
                    info.mode = 0o644
                    info.mtime = 0  # reproducible bytes for the same content
                    tar.addfile(info, io.BytesIO(blob))
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path


# --------------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Bundle:
    """A bundle read into memory and verified: manifest, file contents, who signed it."""

    path: Path | None
    manifest: Manifest
    files: Mapping[str, bytes] = field(repr=False)
    signed_by: str | None = None

    def file(self, name: str) -> bytes:
        try:
            return self.files[name]
        except KeyError:
            raise BundleError(f"{self.path}: bundle has no file {name!r}; it has {sorted(self.files)}") from None

    def probe(self) -> dict[str, Any] | None:
        """The probe arrays (``inputs/<name>``, ``outputs/<artifact>/<name>``...) or None. Never unpickles."""
        name = self.manifest.probe_file
        if name is None:
            return None
        import numpy as np

        with np.load(io.BytesIO(self.file(name)), allow_pickle=False) as npz:
            return {k: npz[k] for k in npz.files}


def read_bundle(
    path: str | os.PathLike,
    trusted_keys: Iterable[str | bytes | os.PathLike] | None = None,
    member_limit_bytes: int = DEFAULT_MEMBER_LIMIT_BYTES,
) -> Bundle:
    """Read, check and verify a bundle.

    With ``trusted_keys`` (public keys: raw bytes, hex, or files of hex) the bundle must carry a
    signature from one of them. Raises :class:`BundleError` (unreadable, unsafe, schema),
    :class:`IntegrityError` (size or hash mismatch) or :class:`SignatureError`.
    """
    path = Path(path)
    source = str(path)
    try:
        tar = tarfile.open(path, mode="r:")
    except FileNotFoundError:
        raise BundleError(f"{source}: no such bundle file") from None
    except (tarfile.TarError, OSError) as exc:
        raise BundleError(
            f"{source}: not an edge bundle (expected a tar archive holding {MANIFEST_NAME}; {exc}). "
            "Is it truncated or a bare model file? Bare .onnx/.tflite files load with edge.runtime.load too."
        ) from exc
    blobs: dict[str, bytes] = {}
    with tar:
        try:
            for member in tar:
                _check_member(member, blobs, member_limit_bytes, source)
                fh = tar.extractfile(member)
                blob = fh.read() if fh is not None else b""
                if len(blob) != member.size:
                    raise BundleError(f"{source}: member {member.name!r} is truncated ({len(blob)} of {member.size} bytes)")
                blobs[member.name] = blob
        except (tarfile.TarError, EOFError, OSError) as exc:
            raise BundleError(f"{source}: archive is corrupt or truncated ({exc})") from exc
    if MANIFEST_NAME not in blobs:
        raise BundleError(f"{source}: bundle has no {MANIFEST_NAME}; members are {sorted(blobs)}")
    manifest_bytes = blobs.pop(MANIFEST_NAME)
    sig_bytes = blobs.pop(SIGNATURE_NAME, None)
    signed_by = None
    keys = load_trusted_keys(trusted_keys) if trusted_keys is not None else []
    if trusted_keys is not None:
        if not keys:
            raise SignatureError(f"{source}: a signature is required but no trusted keys were configured")
        signed_by = _verify(manifest_bytes, sig_bytes, keys, source)
    try:
        data = json.loads(manifest_bytes)
    except ValueError as exc:
        raise BundleError(f"{source}: {MANIFEST_NAME} is not valid JSON ({exc})") from exc
    manifest = _validate_manifest(data)
    listed = {a.file for a in manifest.artifacts}
    extra = sorted(set(blobs) - listed)
    if extra:
        raise BundleError(f"{source}: members {extra} are not listed in the manifest; refusing unlisted content")
    for art in manifest.artifacts:
        blob = blobs.get(art.file)
        if blob is None:
            raise IntegrityError(f"{source}: manifest lists {art.file!r} but the bundle does not contain it")
        if len(blob) != art.size_bytes:
            raise IntegrityError(f"{source}: {art.file}: expected {art.size_bytes} bytes, found {len(blob)}; the bundle is damaged")
        digest = sha256_hex(blob)
        if digest != art.sha256:
            raise IntegrityError(
                f"{source}: {art.file}: sha256 {digest[:16]}... does not match the manifest's {art.sha256[:16]}...; "
                "the bundle was altered or damaged in transfer"
            )
    return Bundle(path, manifest, blobs, signed_by)


def _check_member(member: tarfile.TarInfo, seen: Mapping[str, bytes], limit: int, source: str) -> None:
    name = member.name
    if not member.isreg():
        kind = "link" if (member.issym() or member.islnk()) else "directory" if member.isdir() else "special file"
        raise BundleError(f"{source}: member {name!r} is a {kind}; bundles hold only regular files")
    if name.startswith("/") or ".." in name.split("/") or "/" in name or "\\" in name or not _SAFE_NAME.match(name):
        raise BundleError(f"{source}: member name {name!r} is unsafe (absolute, '..', nested or odd characters)")
    if name in seen:
        raise BundleError(f"{source}: member {name!r} appears twice; refusing an ambiguous bundle")
    cap = MANIFEST_LIMIT_BYTES if name == MANIFEST_NAME else limit
    if member.size > cap:
        raise BundleError(f"{source}: member {name!r} is {member.size} bytes, over the {cap}-byte limit")
