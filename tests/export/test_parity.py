"""Parity metrics and gates on known arrays."""

from __future__ import annotations

import numpy as np
import pytest

from export.parity import check_gates, classification_metrics, gate_hint, macro_f1, regression_metrics
from export.spec import ExportSpec, Gates

SPEC = ExportSpec.from_dict({
    "model": {"name": "m", "version": "1"},
    "inputs": [{"name": "x", "shape": [1, 2]}],
    "outputs": [{"name": "state", "shape": [1, 2], "feature_names": ["roll_rad", "sideslip_rad"]}],
})


def test_regression_metrics_in_output_units():
    ref = np.array([[0.0, 1.0], [1.0, 1.0], [2.0, 1.0], [3.0, 1.0]])
    pred = ref + np.array([[0.1, 0.0], [-0.1, 0.0], [0.1, 0.0], [-0.3, 0.02]])
    m = regression_metrics(pred, ref, ["roll_rad", "sideslip_rad"])
    assert m["columns"]["roll_rad"]["max_abs"] == pytest.approx(0.3)
    assert m["columns"]["roll_rad"]["rmse"] == pytest.approx(np.sqrt((0.01 * 3 + 0.09) / 4))
    assert m["columns"]["roll_rad"]["reference_std"] == pytest.approx(np.std([0, 1, 2, 3]))
    assert m["columns"]["sideslip_rad"]["max_abs"] == pytest.approx(0.02)


def test_gates_name_the_output_column_and_the_excess():
    ref = np.stack([np.linspace(-1, 1, 50), np.linspace(0, 0.1, 50)], 1)
    pred = ref.copy()
    pred[:, 1] += 0.01
    m = regression_metrics(pred, ref, ["roll_rad", "sideslip_rad"])
    plan = SPEC.outputs[0]
    failures = check_gates("model_int8.tflite", "int8", plan, m, Gates())
    assert [f["column"] for f in failures] == ["sideslip_rad"]  # rmse 0.01 > 0.05 x std 0.029
    scaled = regression_metrics(pred, ref, ["roll_rad", "sideslip_rad"], output_scale=np.array([1.0, 0.5]))
    assert scaled["columns"]["sideslip_rad"]["gate_scale"] == 0.5  # the output's normalisation scale
    assert check_gates("model_int8.tflite", "int8", plan, scaled, Gates()) == []
    assert "model_int8.tflite: output state[sideslip_rad]: rmse" in failures[0]["message"]
    assert check_gates("model_int8.tflite", "int8", plan, m, Gates(rmse_abs={"state.sideslip_rad": 0.02})) == []
    assert check_gates("model_int8.tflite", "int8", plan, m, Gates(rmse_abs={"state": 0.001}, max_abs={"state": 1}))
    # FP32 artifacts are held to conversion-level tolerances.
    assert check_gates("model.onnx", "fp32", plan, m, Gates(int8_rmse_rel=1.0)) != []
    hint = gate_hint(failures, per_channel=False, activations="int8", n_calibration=40)
    assert "per-channel" in hint and "40 samples" in hint and "int16" in hint


def test_classification_metrics_and_f1():
    assert macro_f1(np.array([0, 1, 1, 0]), np.array([0, 1, 1, 0]), 2) == 1.0
    assert macro_f1(np.array([0, 0, 0, 0]), np.array([0, 1, 1, 0]), 2) == pytest.approx((2 / 3 + 0) / 2)
    ref = np.array([[2.0, 0.0], [0.0, 2.0], [0.0, 2.0], [2.0, 0.0]])
    pred = np.array([[2.0, 0.0], [0.0, 2.0], [2.0, 0.0], [2.0, 0.0]])
    m = classification_metrics(pred, ref, labels=np.array([0, 1, 1, 0]))
    assert m["argmax_agreement"] == 0.75
    assert m["f1_torch"] == 1.0 and m["f1_delta"] == pytest.approx(m["f1"] - 1.0)
    plan = SPEC.outputs[0]
    failures = check_gates("model_int8.tflite", "int8", plan, m, Gates())
    assert {f["metric"] for f in failures} == {"argmax_agreement", "f1_delta"}
    unlabeled = classification_metrics(pred, ref, labels=None)
    assert unlabeled["f1_against"] == "torch predictions"
