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


def test_calibration_clip_bounds_only_the_quantisers_calibration():
    """ExportOptions.calibration_clip clips the normalised calibration the quantisers see (so one INT8
    input scale suits features with heavy tails); the recorded training range and envelope use the raw
    samples; a bound that is not positive is refused."""
    import numpy as np

    from export import ExportOptions
    from export.errors import SpecError
    from export.pipeline_stages import _to_model_side
    from export.spec import ExportSpec
    from tests.export.conftest import mlp_task

    task = mlp_task(n=64)
    spec = ExportSpec.from_dict(task.spec)
    samples = type("S", (), {"inputs": {"features": task.x.copy()}})()
    samples.inputs["features"][0, 5] = 1e4      # a 2000 σ speed: the heavy tail
    raw, _ = _to_model_side(spec, samples)
    user, module = _to_model_side(spec, samples, clip=3.0)
    assert raw["features"].max() > 1000 and float(np.abs(user["features"]).max()) == 3.0
    assert np.abs(module["features"]).max() == 3.0
    inside = np.abs(raw["features"]) < 3.0
    assert np.array_equal(user["features"][inside], raw["features"][inside])   # ordinary values untouched
    for bad in (0.0, -1.0):
        with pytest.raises(SpecError):
            ExportOptions(calibration_clip=bad)


@pytest.mark.slow
def test_a_clipped_calibration_narrows_the_int8_input_scale(mlp, tmp_path):
    import dataclasses
    import tarfile

    from ai_edge_litert.interpreter import Interpreter

    from export import ExportOptions

    x = mlp.x.copy()
    x[3, 5] = 400.0     # one 77 σ speed in the calibration rows
    # unclipped, that one value sets the input range (scale ~0.3 σ) and the export fails its parity gates
    clipped = export_task(dataclasses.replace(mlp, x=x), tmp_path / "clip.edgebundle",
                          options=ExportOptions(calibration_clip=4.0))

    def input_scale(path):
        with tarfile.open(path) as tar:
            model = tar.extractfile("model_int8.tflite").read()
        return Interpreter(model_content=model).get_input_details()[0]["quantization"][0]
    assert input_scale(clipped.path) <= 8.0 / 255 * 1.001     # at most ±4 σ over the 255 steps
    manifest = read_bundle(clipped.path).manifest.raw
    tfl = next(a for a in manifest["artifacts"] if a["file"] == "model_int8.tflite")
    assert tfl["quantisation"]["calibration_clip"] == 4.0
    assert manifest["inputs"][0]["training_range"]["max"][5] == pytest.approx(400.0)   # recorded unclipped
