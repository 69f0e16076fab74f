"""The EdgeTPU compatibility check without the compiler."""

from __future__ import annotations

import numpy as np
import pytest

from export import edgetpu

tf = pytest.importorskip("tensorflow")
pytest.importorskip("ai_edge_litert")


def _int8_tflite(fn, shape):
    concrete = tf.function(fn, input_signature=[tf.TensorSpec(shape, tf.float32)]).get_concrete_function()
    conv = tf.lite.TFLiteConverter.from_concrete_functions([concrete])
    data = np.random.default_rng(0).normal(size=(32,) + tuple(shape[1:])).astype(np.float32)
    conv.optimizations = [tf.lite.Optimize.DEFAULT]
    conv.representative_dataset = lambda: ([data[i:i + 1]] for i in range(32))
    conv.target_spec.supported_ops = [tf.lite.OpsSet.TFLITE_BUILTINS_INT8]
    conv.inference_input_type = conv.inference_output_type = tf.int8
    return conv.convert()


W = tf.constant(np.random.default_rng(1).normal(size=(6, 4)).astype(np.float32))


def test_first_unsupported_op_is_named_with_what_follows_it():
    # FULLY_CONNECTED maps; a GATHER (not in the EdgeTPU table) makes the compiler stop there.
    model = _int8_tflite(lambda x: tf.tanh(tf.gather(tf.matmul(x, W), [0, 2], axis=1)), (1, 6))
    report = edgetpu.compatibility_report(model)
    assert report["compatible"] is False
    first = report["first_unsupported"]
    assert first["op"] == "GATHER" and "not in the EdgeTPU supported-op table" in first["reason"]
    ops = [o["op"] for o in report["ops"]]
    assert ops.index("GATHER") == report["ops_before_first_unsupported"] == first["index"]
    assert "everything after it run on the CPU" in report["note"]
    assert report["model_problems"] == []


def test_a_mappable_model_is_compatible_and_float_io_is_a_problem():
    model = _int8_tflite(lambda x: tf.nn.relu(tf.matmul(x, W)), (1, 6))
    report = edgetpu.compatibility_report(model)
    assert report["compatible"] and report["first_unsupported"] is None
    concrete = tf.function(lambda x: tf.matmul(x, W), input_signature=[tf.TensorSpec((1, 6), tf.float32)]).get_concrete_function()
    float_model = tf.lite.TFLiteConverter.from_concrete_functions([concrete]).convert()
    report = edgetpu.compatibility_report(float_model)
    assert not report["compatible"]
    assert any("8-bit I/O" in p["reason"] for p in report["model_problems"])
    assert "float32" in report["first_unsupported"]["reason"]


def test_rank_rule():
    assert edgetpu._rank_problem([1, 32, 32, 16]) is None  # NHWC with batch 1: 3 innermost > 1
    assert "outside the 3 innermost" in edgetpu._rank_problem([2, 32, 32, 16])
    assert edgetpu._rank_problem([1, 20, 29]) is None


def test_compile_without_the_compiler_is_a_clear_error(tmp_path, monkeypatch):
    from export.errors import StageError

    monkeypatch.setenv("PATH", str(tmp_path))
    assert edgetpu.compiler_path() is None
    with pytest.raises(StageError, match="edgetpu_compiler is not on PATH"):
        edgetpu.compile_edgetpu(tmp_path / "m.tflite", tmp_path, tmp_path / "log")
