"""The runtime against models whose maths is known: every installed backend, float in / float out."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

import edge.runtime as rt
from edge.bundle import read_bundle, write_bundle
from edge.errors import BundleError, InitialisationError, InputError, OperationError


def _outputs(model, xs):
    return np.stack([model(x[None]).copy()[0] for x in xs])


@pytest.mark.parametrize("backend,precision,tol", [("onnx", None, 1e-5), ("tflite", "fp32", 1e-5)])
def test_float_backends_match_reference(mlp_bundle, rng, backend, precision, tol):
    path, mlp = mlp_bundle
    xs = mlp.sample_inputs(64, rng)
    with rt.load(path, backend=backend, precision=precision) as model:
        got = _outputs(model, xs)
    np.testing.assert_allclose(got, mlp.physical(xs.astype(np.float64)), atol=tol * 10, rtol=tol)


@pytest.mark.parametrize("spelled,artifact", [("tflite-fp32", "model_fp32.tflite"), ("tflite-int8", "model_int8.tflite"),
                                              ("onnx-fp32", "model.onnx"),
                                              ("auto-fp32", "model_fp32.tflite")])
def test_backend_may_carry_the_precision_as_edge_bench_spells_it(mlp_bundle, spelled, artifact):
    path, _mlp = mlp_bundle
    with rt.load(path, backend=spelled) as model:
        assert model.selection.artifact == artifact
    assert rt.split_backend("tflite") == ("tflite", None) and rt.split_backend("tflite", "fp32") == ("tflite", "fp32")
    with pytest.raises(ValueError, match="names precision 'fp32' but precision='int8'"):
        rt.load(path, backend="tflite-fp32", precision="int8")
    with pytest.raises(ValueError, match="optionally with -fp32 or -int8"):
        rt.load(path, backend="tflite-fp16")
    with pytest.raises(BundleError, match="no ONNX artifact of precision int8"):  # this bundle has no INT8 ONNX
        rt.load(path, backend="onnx-int8")


def test_onnx_and_tflite_agree(mlp_bundle, rng):
    path, mlp = mlp_bundle
    xs = mlp.sample_inputs(64, rng)
    a = _outputs(rt.load(path, backend="onnx"), xs)
    b = _outputs(rt.load(path, backend="tflite", precision="fp32"), xs)
    np.testing.assert_allclose(a, b, atol=1e-5)


def test_int8_model_takes_and_returns_floats_in_physical_units(mlp_bundle, rng):
    path, mlp = mlp_bundle
    model = rt.load(path, backend="tflite", precision="int8")
    assert model.backend.inputs[0].dtype == np.int8 and model.backend.outputs[0].dtype == np.int8
    xs = mlp.sample_inputs(300, rng)
    got = _outputs(model, xs)
    ref = mlp.physical(xs.astype(np.float64))
    assert got.dtype == np.float32
    err = np.abs(got - ref)
    # INT8: the error is a few output quantisation steps, far below the signal's spread.
    spread = ref.std(axis=0)
    assert (err.mean(axis=0) < 0.05 * spread).all(), (err.mean(axis=0), spread)
    assert np.corrcoef(got[:, 0], ref[:, 0])[0, 1] > 0.99


def test_int8_quantisation_uses_the_tensor_scale_and_zero_point(mlp_bundle):
    """The native int8 input equals round(x_norm / scale + zero_point), clipped."""
    path, mlp = mlp_bundle
    model = rt.load(path, backend="tflite", precision="int8")
    native = model.backend.inputs[0]
    x = (mlp.mean + mlp.std * np.linspace(-1.5, 1.5, mlp.n_in)).astype(np.float32)[None]
    model(x)
    expected = np.clip(np.rint((x - mlp.mean) / mlp.std / native.scale + native.zero_point), -128, 127).astype(np.int8)
    np.testing.assert_array_equal(model.backend.input_buffers[0], expected)
    huge = (mlp.mean + 1e4 * mlp.std).astype(np.float32)[None]
    model(huge)
    assert (model.backend.input_buffers[0] == 127).all()


def test_auto_prefers_int8_tflite_and_says_why(mlp_bundle):
    model = rt.load(mlp_bundle[0])
    assert model.selection.backend == "tflite" and model.selection.precision == "int8"
    assert "preferred" in model.selection.reason
    assert rt.load(mlp_bundle[0], backend="onnx").selection.precision == "fp32"


def test_input_validation_says_what_was_expected(mlp_bundle):
    path, mlp = mlp_bundle
    model = rt.load(path, backend="onnx")
    ok = np.asarray(mlp.mean, np.float32)
    assert model(ok).shape == (1, 2)  # a single sample without the batch axis is accepted
    assert model(features=ok[None]).shape == (1, 2)
    with pytest.raises(InputError, match=r"expected shape \[1, 6\].*got \[1, 5\]"):
        model(ok[None, :5])
    with pytest.raises(InputError, match="dtype int64"):
        model(np.zeros((1, 6), np.int64))
    bad = ok.copy()
    bad[3] = np.nan
    with pytest.raises(InputError, match=r"NaN/inf in feature\(s\) \['f3'\]"):
        model(bad)
    bad[3] = np.inf
    with pytest.raises(InputError, match="f3"):
        model(bad)
    with pytest.raises(InputError, match="expected 1 input"):
        model(ok, ok)
    with pytest.raises(InputError, match="missing"):
        model(wrong=ok)
    with pytest.raises(InputError, match="numpy array"):
        model(object())


def test_nan_is_rejected_on_int8_path_too(mlp_bundle):
    model = rt.load(mlp_bundle[0], backend="tflite", precision="int8")
    x = np.full((1, 6), np.nan, np.float32)
    with pytest.raises(InputError, match="NaN"):
        model(x)


def test_outputs_are_reused_read_only_buffers(mlp_bundle, rng):
    path, mlp = mlp_bundle
    model = rt.load(path, backend="onnx")
    xs = mlp.sample_inputs(2, rng)
    a = model(xs[:1])
    first = a.copy()
    b = model(xs[1:])
    assert a is b or np.shares_memory(a, b)
    assert not np.allclose(first, b)
    with pytest.raises(ValueError):
        a[0, 0] = 1.0


def test_bare_model_files_load(mlp_bundle, tmp_path, rng):
    path, mlp = mlp_bundle
    bundle = read_bundle(path)
    (tmp_path / "m.onnx").write_bytes(bundle.file("model.onnx"))
    (tmp_path / "m.tflite").write_bytes(bundle.file("model_fp32.tflite"))
    xn = rng.standard_normal((1, 6)).astype(np.float32)  # bare files take the model's own (normalised) inputs
    ref = mlp.normalised(xn.astype(np.float64))
    np.testing.assert_allclose(rt.load(tmp_path / "m.onnx")(xn), ref, atol=1e-4)
    np.testing.assert_allclose(rt.load(tmp_path / "m.tflite")(xn), ref, atol=1e-4)


def test_truncated_and_foreign_model_files_are_reported_as_such(mlp_bundle, tmp_path):
    bundle = read_bundle(mlp_bundle[0])
    (tmp_path / "cut.tflite").write_bytes(bundle.file("model_fp32.tflite")[:300])
    (tmp_path / "cut.onnx").write_bytes(bundle.file("model.onnx")[:100])
    (tmp_path / "png.tflite").write_bytes(b"\x89PNG\r\n\x1a\n" * 10)
    for name in ("cut.tflite", "cut.onnx", "png.tflite"):
        with pytest.raises(BundleError):
            rt.load(tmp_path / name)


def test_edgetpu_failure_explains_and_falls_back_only_when_allowed(mlp_bundle, tmp_path):
    path, mlp = mlp_bundle
    b = read_bundle(path)
    manifest = b.manifest.to_dict()
    files = dict(b.files)
    tpu = dict(next(a for a in manifest["artifacts"] if a["file"] == "model_int8.tflite"))
    tpu.update(file="model_int8_edgetpu.tflite", target="edgetpu")
    manifest["artifacts"].append(tpu)
    files["model_int8_edgetpu.tflite"] = files["model_int8.tflite"]
    tpu_path = write_bundle(tmp_path / "tpu.edgebundle", manifest, files)

    def missing_library():
        return rt.backends.load_edgetpu_delegate(library="libedgetpu-does-not-exist.so.1")

    with pytest.raises(InitialisationError, match="plugdev"):
        rt.load(tpu_path, backend="edgetpu", delegate_loader=missing_library)
    fallback = rt.load(tpu_path, backend="edgetpu", delegate_loader=missing_library, allow_cpu_fallback=True)
    assert fallback.selection.backend == "tflite" and "skipped edgetpu" in fallback.selection.reason
    auto = rt.load(tpu_path, delegate_loader=missing_library)
    assert auto.selection.artifact == "model_int8.tflite"


def test_invoke_failure_becomes_operation_error(mlp_bundle):
    model = rt.load(mlp_bundle[0], backend="onnx")

    def broken():
        raise RuntimeError("device unplugged")

    model._invoke = broken
    with pytest.raises(OperationError, match="device unplugged"):
        model(np.zeros(6, np.float32))


def test_layout_permutation_for_image_inputs(tmp_path, rng):
    """An NCHW ONNX model fed NHWC frames through tensor_map perms, in and out."""
    from onnx import TensorProto, helper, numpy_helper

    gain = np.array([2.0, -3.0], np.float32).reshape(1, 2, 1, 1)
    graph = helper.make_graph(
        [helper.make_node("Mul", ["img", "gain"], ["out"])], "scale",
        [helper.make_tensor_value_info("img", TensorProto.FLOAT, [1, 2, 3, 4])],
        [helper.make_tensor_value_info("out", TensorProto.FLOAT, [1, 2, 3, 4])],
        initializer=[numpy_helper.from_array(gain, "gain")],
    )
    model_bytes = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]).SerializeToString()
    manifest = {
        "model": {"name": "perm", "version": "1"},
        "inputs": [{"name": "frame", "shape": [1, 3, 4, 2], "layout": "NHWC"}],
        "outputs": [{"name": "scaled", "shape": [1, 3, 4, 2], "layout": "NHWC"}],
        "artifacts": [{"file": "model.onnx", "role": "model", "format": "onnx", "precision": "fp32",
                       "tensor_map": {"inputs": [{"name": "frame", "tensor": "img", "perm": [0, 3, 1, 2]}],
                                      "outputs": [{"name": "scaled", "tensor": "out", "perm": [0, 3, 1, 2]}]}}],
    }
    path = write_bundle(tmp_path / "perm.edgebundle", manifest, {"model.onnx": model_bytes})
    frame = rng.standard_normal((1, 3, 4, 2)).astype(np.float32)
    got = rt.load(path)(frame)
    np.testing.assert_allclose(got, frame * np.array([2.0, -3.0], np.float32), rtol=1e-6)


def _printed_by(code: str) -> str:
    """What a fresh interpreter prints running ``code`` (so what it imports is measured alone), stripped."""
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()


def test_importing_the_runtime_loads_no_backend_or_training_library():
    code = (
        "import sys, edge, edge.runtime, edge.bundle, edge.runtime.bench\n"
        "heavy = [m for m in ('onnxruntime', 'ai_edge_litert', 'tflite_runtime', 'torch', 'tensorflow', 'cv2', 'matplotlib') if m in sys.modules]\n"
        "print(heavy)\n"
    )
    assert _printed_by(code) == "[]"


def test_cli_help_imports_nothing_heavy():
    code = (
        "import sys\nfrom edge.cli import main\n"
        "try:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
        "print([m for m in ('numpy', 'onnxruntime', 'torch', 'tensorflow') if m in sys.modules])\n"
    )
    assert _printed_by(code).splitlines()[-1] == "[]"
