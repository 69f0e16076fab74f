"""The export records each input's training range (the calibration set's per-feature min and max), and
the device's range guard holds inputs to it (issue 13 item 15)."""

from __future__ import annotations

import pytest

pytest.importorskip("onnx2tf")

from edge.bundle import read_bundle  # noqa: E402
from tests.export.conftest import export_task  # noqa: E402


@pytest.mark.slow
def test_the_training_range_is_recorded_and_guards_the_inputs(mlp, tmp_path):
    import edge.runtime

    result = export_task(mlp, tmp_path / "m.edgebundle")
    recorded = read_bundle(result.path).manifest.raw["inputs"][0]["training_range"]
    calib = mlp.x[: len(mlp.x) - int(round(len(mlp.x) * 0.2))]  # the pipeline holds back the tail for parity
    assert recorded["min"] == pytest.approx(calib.min(axis=0).tolist())
    assert recorded["max"] == pytest.approx(calib.max(axis=0).tolist())
    model = edge.runtime.load(result.path, backend="tflite", range_guard="flag")
    assert model.input_ranges["features"].source == "manifest training_range"
    model(mlp.x[:1])
    assert not model.out_of_range
    far = mlp.x[:1].copy()
    far[0, 2] = 1e6  # a roll rate no van reaches: INT8 would saturate it silently
    model(far)
    assert model.out_of_range
