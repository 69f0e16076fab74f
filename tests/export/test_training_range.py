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
    _check_the_envelope(result.path, calib, tmp_path)


def _check_the_envelope(path, calib, tmp_path):
    """Issue 16: the shared export stage fits the Mahalanobis envelope (edge.runtime.envelope) on the
    calibration rows; the device reads it, `edge info` shows it or says a bundle has none."""
    import edge.runtime
    from edge.runtime.envelope import envelope_of
    from edge.runtime.info_cmd import format_manifest
    from tests.model_factory import reversioned_bundle

    manifest = read_bundle(path).manifest
    record = manifest.raw["inputs"][0]["envelope"]
    assert record["samples"] == len(calib) and record["mean"] == pytest.approx(calib.mean(axis=0).tolist())
    envelope = envelope_of(edge.runtime.load(path, backend="onnx"))
    inside = sum(envelope.inside(row[None]) for row in calib)
    assert inside >= 0.998 * len(calib)  # the threshold is 1.25 x the 0.999 quantile of these rows
    assert "envelope features: mahalanobis distance over 6 features" in format_manifest(manifest)

    def drop_envelope(m):
        m["inputs"][0].pop("envelope")
    old = reversioned_bundle(path, tmp_path / "old.edgebundle", "0.0.1", edit=drop_envelope)
    assert envelope_of(edge.runtime.load(old, backend="onnx")) is None
    assert "none recorded" in format_manifest(read_bundle(old).manifest)


def test_feature_and_window_inputs_get_an_envelope_and_images_none():
    import numpy as np

    from export.pipeline_stages import _envelope

    rng = np.random.default_rng(0)
    nc = _envelope({"shape": [1, 4], "layout": "NC"}, rng.normal(size=(300, 1, 4)))["envelope"]
    assert len(nc["mean"]) == 4 and len(nc["whitening"]) == 4 and nc["samples"] == 300
    ntc = _envelope({"shape": [1, 8, 3], "layout": "NTC"}, rng.normal(size=(50, 1, 8, 3)))["envelope"]
    assert len(ntc["mean"]) == 3 and ntc["samples"] == 400  # one row per time step
    assert _envelope({"shape": [1, 32, 32, 3], "layout": "NHWC"}, rng.normal(size=(5, 1, 32, 32, 3))) == {}
    assert _envelope({"shape": [1, 8, 3], "layout": "NHWC"}, rng.normal(size=(5, 1, 8, 3))) == {}
