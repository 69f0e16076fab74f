"""Re-quantising a bundle's INT8 ONNX artifact from its own FP32 ONNX (export.requantize): only that
artifact, its parity and its probe change; the data must be the export's own."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

pytest.importorskip("onnxruntime")
pytest.importorskip("onnx2tf")

from edge.bundle import read_bundle, write_bundle  # noqa: E402
from edge.deploy.probe import probe_check  # noqa: E402
from export.errors import SpecError, StageError  # noqa: E402
from export.pipeline import ExportOptions, _sample_sets  # noqa: E402
from export.requantize import INT8_ONNX, requantize_bundle, spec_from_manifest  # noqa: E402

pytestmark = pytest.mark.slow


def _export_sets(task, bundle):
    """The calibration and evaluation sets the export used (the pipeline's own split of the task's data)."""
    spec = spec_from_manifest(bundle.manifest)
    return _sample_sets(spec, {task.spec["inputs"][0]["name"]: task.x}, None, ExportOptions())


def _with_s8s8_int8_onnx(src, dst, calib_model_side):
    """``src`` rewritten with an S8S8 INT8 ONNX artifact, as bundles were quantised before U8U8."""
    from onnxruntime.quantization import (
        CalibrationDataReader,
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )

    bundle = read_bundle(src)
    fp32 = dst.parent / "fp32.onnx"
    fp32.write_bytes(bundle.file("model.onnx"))

    class Reader(CalibrationDataReader):
        def __init__(self):
            n = len(next(iter(calib_model_side.values())))
            self._it = iter({k: v[i:i + 1] for k, v in calib_model_side.items()} for i in range(n))

        def get_next(self):
            return next(self._it, None)

    s8 = dst.parent / "s8s8.onnx"
    quantize_static(str(fp32), str(s8), Reader(), quant_format=QuantFormat.QDQ, per_channel=True,
                    activation_type=QuantType.QInt8, weight_type=QuantType.QInt8,
                    calibrate_method=CalibrationMethod.MinMax)
    files = {name: bundle.file(name) for name in bundle.files}
    files[INT8_ONNX] = s8.read_bytes()
    write_bundle(dst, bundle.manifest.to_dict(), files)
    return dst


def _weight_dtypes(onnx_bytes):
    import onnx

    model = onnx.load_from_string(onnx_bytes)
    return {onnx.helper.tensor_dtype_to_np_dtype(t.data_type) for t in model.graph.initializer
            if t.name.endswith(("weight_quantized", "_quantized")) and len(t.dims) > 1}


def test_requantize_rebuilds_only_the_int8_onnx_with_unsaturable_weights(cnn, cnn_bundle, tmp_path):
    from export.requantize import _model_side

    original = read_bundle(cnn_bundle.path)
    calib, evalset = _export_sets(cnn, original)
    model_side = _model_side(spec_from_manifest(original.manifest), calib)
    old = _with_s8s8_int8_onnx(cnn_bundle.path, tmp_path / "old.edgebundle", model_side)
    before = read_bundle(old)
    assert _weight_dtypes(before.file(INT8_ONNX)) == {np.dtype(np.int8)}

    requantize_bundle(old, calib, evalset)

    after = read_bundle(old)
    for name in before.files:
        if name not in (INT8_ONNX, "probe.npz"):
            assert after.file(name) == before.file(name), f"{name} changed"
    assert _weight_dtypes(after.file(INT8_ONNX)) == {np.dtype(np.uint8)}
    entry = after.manifest.artifact(INT8_ONNX).raw
    assert entry["quantisation"]["scheme"] == "U8U8"
    assert after.manifest.raw["provenance"]["requantised"]["previous_sha256"] == before.manifest.artifact(INT8_ONNX).sha256
    assert after.manifest.raw["parity"]["measured_on"]["kernel_class"]
    assert after.manifest.raw["parity"]["artifacts"][INT8_ONNX] == entry["parity"]
    # Every artifact replays its probe on the written bundle, the new one against its own new outputs.
    import edge.runtime

    for art in after.manifest.models:
        assert probe_check(edge.runtime.load(old, artifact=art.file, num_threads=1)).passed, art.file
    probe_before, probe_after = before.probe(), after.probe()
    assert np.array_equal(probe_before["inputs/image"], probe_after["inputs/image"])


def test_requantize_refuses_data_that_is_not_the_exports_and_writes_nothing(cnn, cnn_bundle, tmp_path):
    bundle = shutil.copy(cnn_bundle.path, tmp_path / "b.edgebundle")
    calib, evalset = _export_sets(cnn, read_bundle(bundle))
    from export.data import SampleSet

    shifted = SampleSet({k: v[::-1].copy() * 0.9 for k, v in evalset.inputs.items()}, None, "other data")
    data = open(bundle, "rb").read()
    with pytest.raises(StageError) as err:
        requantize_bundle(bundle, calib, shifted)
    assert "not the export's data" in str(err.value)
    assert open(bundle, "rb").read() == data


def test_requantize_refuses_a_signed_bundle(cnn, cnn_bundle, tmp_path):
    from edge.bundle import generate_signing_key, load_signing_key

    generate_signing_key(tmp_path / "k.pem", tmp_path / "k.pub")
    src = read_bundle(cnn_bundle.path)
    signed = tmp_path / "signed.edgebundle"
    write_bundle(signed, src.manifest.to_dict(), {n: src.file(n) for n in src.files},
                 signing_key=load_signing_key(tmp_path / "k.pem"))
    calib, evalset = _export_sets(cnn, src)
    with pytest.raises(SpecError) as err:
        requantize_bundle(signed, calib, evalset)
    assert "void its signature" in str(err.value)
