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

The package, one job per module: :mod:`~edge.bundle.manifest` (the format's names and the manifest's
classes), :mod:`~edge.bundle.schema` (validation), :mod:`~edge.bundle.signing` (Ed25519 keys and
signatures), :mod:`~edge.bundle.reader` and :mod:`~edge.bundle.writer`. Import from ``edge.bundle``.

Example::

    write_bundle("m.edgebundle", manifest_dict, {"model.onnx": onnx_bytes}, signing_key=key)
    bundle = read_bundle("m.edgebundle", trusted_keys=[public_key_bytes])
    onnx_bytes = bundle.file("model.onnx")
"""

from edge.bundle.manifest import (
    BUNDLE_SUFFIX,
    DEFAULT_MEMBER_LIMIT_BYTES,
    DEFAULT_TOTAL_LIMIT_BYTES,
    DTYPES,
    FORMAT_NAME,
    FORMATS,
    MANIFEST_DEPTH_LIMIT,
    MANIFEST_LIMIT_BYTES,
    MANIFEST_NAME,
    MEMBER_COUNT_LIMIT,
    NORMALISATION_KINDS,
    PRECISIONS,
    ROLES,
    SCHEMA_VERSION,
    SIGNATURE_LIMIT_BYTES,
    SIGNATURE_NAME,
    TASKS,
    Artifact,
    Manifest,
    Normalisation,
    TensorBinding,
    TensorSpec,
    sha256_hex,
)
from edge.bundle.reader import Bundle, read_bundle
from edge.bundle.signing import generate_signing_key, key_id, load_signing_key, load_trusted_keys, public_key_hex
from edge.bundle.writer import write_bundle

__all__ = [
    "BUNDLE_SUFFIX", "DEFAULT_MEMBER_LIMIT_BYTES", "DEFAULT_TOTAL_LIMIT_BYTES", "DTYPES", "FORMAT_NAME", "FORMATS",
    "MANIFEST_DEPTH_LIMIT", "MANIFEST_LIMIT_BYTES", "MANIFEST_NAME", "MEMBER_COUNT_LIMIT", "NORMALISATION_KINDS",
    "PRECISIONS", "ROLES", "SCHEMA_VERSION", "SIGNATURE_LIMIT_BYTES", "SIGNATURE_NAME", "TASKS",
    "Artifact", "Bundle", "Manifest", "Normalisation", "TensorBinding", "TensorSpec",
    "generate_signing_key", "key_id", "load_signing_key", "load_trusted_keys", "public_key_hex",
    "read_bundle", "sha256_hex", "write_bundle",
]
