"""Small models built directly with onnx.helper and TensorFlow's converter, independent of ``export``,
so the runtime's tests and benchmarks check the runtime against models whose maths is known.

An MLP ``y = relu(x_n @ W1 + b1) @ W2 + b2`` on normalised inputs ``x_n = (x - mean) / std``, as ONNX
(FP32) and as TFLite (FP32 and full-integer INT8 with int8 input/output), with the same weights.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass
class Mlp:
    w1: np.ndarray
    b1: np.ndarray
    w2: np.ndarray
    b2: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    out_mean: np.ndarray
    out_std: np.ndarray

    @property
    def n_in(self) -> int:
        return self.w1.shape[0]

    @property
    def n_out(self) -> int:
        return self.w2.shape[1]

    def normalised(self, x_n: np.ndarray) -> np.ndarray:
        """The network on already-normalised inputs, giving normalised outputs (what the artifacts compute)."""
        return np.maximum(x_n @ self.w1 + self.b1, 0.0) @ self.w2 + self.b2

    def physical(self, x: np.ndarray) -> np.ndarray:
        """What a loaded bundle must compute: physical inputs in, physical outputs out."""
        return self.normalised((x - self.mean) / self.std) * self.out_std + self.out_mean

    def sample_inputs(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return (rng.standard_normal((n, self.n_in)) * self.std + self.mean).astype(np.float32)


def make_mlp(n_in: int = 6, hidden: int = 32, n_out: int = 2, seed: int = 0) -> Mlp:
    rng = np.random.default_rng(seed)
    return Mlp(
        w1=(rng.standard_normal((n_in, hidden)) / np.sqrt(n_in)).astype(np.float32),
        b1=(rng.standard_normal(hidden) * 0.1).astype(np.float32),
        w2=(rng.standard_normal((hidden, n_out)) / np.sqrt(hidden)).astype(np.float32),
        b2=(rng.standard_normal(n_out) * 0.1).astype(np.float32),
        mean=rng.uniform(-5, 5, n_in).astype(np.float32),
        std=rng.uniform(0.5, 3, n_in).astype(np.float32),
        out_mean=rng.uniform(-1, 1, n_out).astype(np.float32),
        out_std=rng.uniform(0.1, 2, n_out).astype(np.float32),
    )


def mlp_onnx(mlp: Mlp, input_name: str = "features", output_name: str = "state") -> bytes:
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    inits = [numpy_helper.from_array(a, n) for a, n in ((mlp.w1, "w1"), (mlp.b1, "b1"), (mlp.w2, "w2"), (mlp.b2, "b2"))]
    nodes = [
        helper.make_node("MatMul", [input_name, "w1"], ["h0"]),
        helper.make_node("Add", ["h0", "b1"], ["h1"]),
        helper.make_node("Relu", ["h1"], ["h2"]),
        helper.make_node("MatMul", ["h2", "w2"], ["o0"]),
        helper.make_node("Add", ["o0", "b2"], [output_name]),
    ]
    graph = helper.make_graph(
        nodes, "mlp",
        [helper.make_tensor_value_info(input_name, TensorProto.FLOAT, [1, mlp.n_in])],
        [helper.make_tensor_value_info(output_name, TensorProto.FLOAT, [1, mlp.n_out])],
        initializer=inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model.SerializeToString()


#: A directory of TFLite files built earlier (``.ci/aarch64.sh`` fills it on the host, where TensorFlow
#: is installed, and the emulated Pi, which has no TensorFlow, reads it): keyed by the weights and options.
TFLITE_CACHE_ENV = "EDGE_TEST_TFLITE_CACHE"


def mlp_tflite(mlp: Mlp, int8: bool, calibration_n: int = 256) -> bytes:
    """TFLite from the same weights; with ``int8`` a full-integer model (int8 in and out) calibrated on
    normalised inputs drawn like the physical ones. With ``$EDGE_TEST_TFLITE_CACHE`` set, a model built
    before with the same weights is read from there (and a new one stored); without TensorFlow and
    without a cached file the calling test is skipped."""
    import hashlib
    import os

    cache = os.environ.get(TFLITE_CACHE_ENV)
    key = hashlib.sha256(b"".join(np.ascontiguousarray(a, np.float32).tobytes() for a in (mlp.w1, mlp.b1, mlp.w2, mlp.b2))
                         + f"|int8={int8}|n={calibration_n}|v1".encode()).hexdigest()[:24]
    cached = Path(cache) / f"mlp-{key}.tflite" if cache else None
    if cached is not None and cached.exists():
        return cached.read_bytes()
    model = _convert_mlp_tflite(mlp, int8, calibration_n)
    if cached is not None:
        cached.parent.mkdir(parents=True, exist_ok=True)
        cached.write_bytes(model)
    return model


def _convert_mlp_tflite(mlp: Mlp, int8: bool, calibration_n: int) -> bytes:
    import os

    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    try:
        import tensorflow as tf
    except ImportError:
        import pytest

        pytest.skip(f"TensorFlow is not installed and ${TFLITE_CACHE_ENV} holds no TFLite of this MLP "
                    "(.ci/aarch64.sh builds them on the host first)")

    w1, b1, w2, b2 = (tf.constant(a) for a in (mlp.w1, mlp.b1, mlp.w2, mlp.b2))

    @tf.function(input_signature=[tf.TensorSpec([1, mlp.n_in], tf.float32, name="features")])
    def forward(x):
        return tf.matmul(tf.nn.relu(tf.matmul(x, w1) + b1), w2) + b2

    converter = tf.lite.TFLiteConverter.from_concrete_functions([forward.get_concrete_function()], None)
    if int8:
        rng = np.random.default_rng(99)

        def representative():
            for _ in range(calibration_n):
                yield [rng.standard_normal((1, mlp.n_in)).astype(np.float32)]

        converter.optimizations = [tf.lite.Optimize.DEFAULT]
        converter.representative_dataset = representative
        converter.target_spec.supported_ops = [tf.lite.OpsSet.TFLITE_BUILTINS_INT8]
        converter.inference_input_type = tf.int8
        converter.inference_output_type = tf.int8
    return converter.convert()


def _tensor_names(tflite_bytes: bytes) -> tuple[str, str]:
    from edge.runtime.backends import import_tflite

    interp = import_tflite().Interpreter(model_content=tflite_bytes)
    return interp.get_input_details()[0]["name"], interp.get_output_details()[0]["name"]


def mlp_manifest(mlp: Mlp, files: dict[str, bytes], rate_hz: float = 50.0) -> dict:
    names_in = [f"f{i}" for i in range(mlp.n_in)]
    names_out = [f"y{i}" for i in range(mlp.n_out)]
    artifacts = []
    for file in files:
        fmt = "onnx" if file.endswith(".onnx") else "tflite"
        precision = "int8" if "int8" in file else "fp32"
        if fmt == "onnx":
            tin, tout = "features", "state"
        else:
            tin, tout = _tensor_names(files[file])
        artifacts.append({
            "file": file, "role": "model", "format": fmt, "precision": precision,
            "tensor_map": {"inputs": [{"name": "features", "tensor": tin}], "outputs": [{"name": "state", "tensor": tout}]},
        })
    return {
        "model": {"name": "test_mlp", "version": "0.0.1", "task": "regression"},
        "rate_hz": rate_hz,
        "inputs": [{"name": "features", "shape": [1, mlp.n_in], "dtype": "float32", "feature_names": names_in,
                    "layout": "NC", "normalisation": {"kind": "standard", "mean": mlp.mean.tolist(), "std": mlp.std.tolist()}}],
        "outputs": [{"name": "state", "shape": [1, mlp.n_out], "dtype": "float32", "feature_names": names_out,
                     "normalisation": {"kind": "standard", "mean": mlp.out_mean.tolist(), "std": mlp.out_std.tolist()}}],
        "artifacts": artifacts,
        "provenance": {"command": "tests/model_factory.py"},
    }


def build_mlp_bundle(directory: Path, mlp: Mlp | None = None, tflite: bool = True, signing_key=None) -> tuple[Path, Mlp]:
    """Write a bundle with model.onnx and (with ``tflite``) model_fp32.tflite and model_int8.tflite."""
    from edge.bundle import write_bundle

    mlp = mlp or make_mlp()
    files = {"model.onnx": mlp_onnx(mlp)}
    if tflite:
        files["model_fp32.tflite"] = mlp_tflite(mlp, int8=False)
        files["model_int8.tflite"] = mlp_tflite(mlp, int8=True)
    path = write_bundle(Path(directory) / "mlp.edgebundle", mlp_manifest(mlp, files), files, signing_key=signing_key)
    return path, mlp


def reversioned_bundle(bundle, out, version: str, edit=None):
    """A copy of ``bundle`` with another model version in its manifest: the same model, but a new
    install for ``edge flash`` (which skips a bundle identical to the current one). ``edit``: a
    function that changes the manifest dict in place too (e.g. the physics constants it records)."""
    import json
    import tarfile

    from edge.bundle import write_bundle

    with tarfile.open(bundle) as tar:
        files = {m.name: tar.extractfile(m).read() for m in tar.getmembers() if m.isfile()}
    manifest = json.loads(files.pop("manifest.json"))
    files.pop("manifest.sig", None)
    manifest["model"]["version"] = version
    if edit is not None:
        edit(manifest)
    return write_bundle(out, manifest, files)


def wait_until_settled(reloader, timeout_s: float = 60.0) -> None:
    """Wait (wall clock) until a ModelReloader's thread has finished preparing: in a lockstep HIL run
    the simulated clock stands still meanwhile, so the swap (or refusal) lands at a known cycle."""
    import time

    deadline = time.monotonic() + timeout_s
    while reloader.state == "loading":
        if time.monotonic() > deadline:
            raise AssertionError(f"the reloader did not finish preparing within {timeout_s} s")
        time.sleep(0.01)
