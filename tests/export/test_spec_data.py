"""Bad input to the export: specs that cannot be exported and calibration data that cannot be trusted.
None of these need a converter; each must fail before any work with an error that says what to do."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from export.data import load_samples
from export.errors import CalibrationError, SpecError
from export.spec import ExportSpec, Gates

SPEC = {
    "model": {"name": "m", "version": "1", "task": "regression"},
    "inputs": [{"name": "sequence", "shape": [1, 5, 3], "normalisation": {"kind": "standard", "mean": [0, 1, 2], "std": [1, 2, 3]}}],
    "outputs": [{"name": "y", "shape": [1, 2], "units": ["rad", "rad"]}],
}


def spec_with(**changes):
    data = copy.deepcopy(SPEC)
    data["inputs"][0].update(changes)
    return data


def test_defaults_layouts_and_perms():
    spec = ExportSpec.from_dict(SPEC)
    assert spec.inputs[0].layout == "NTC" and spec.inputs[0].module_perm is None
    image = ExportSpec.from_dict(spec_with(shape=[1, 8, 8, 3], layout="NHWC"))
    assert image.inputs[0].module_layout == "NCHW"
    assert image.inputs[0].module_perm == (0, 3, 1, 2)
    assert image.inputs[0].module_shape == (1, 3, 8, 8)
    assert "module_layout" not in image.manifest_part["inputs"][0]


@pytest.mark.parametrize("shape", [[1, None, 3], [1, -1, 3], [1, "time", 3], []])
def test_dynamic_shapes_are_rejected(shape):
    with pytest.raises(SpecError, match="fixed positive size"):
        ExportSpec.from_dict(spec_with(shape=shape))


def test_other_bad_specs():
    with pytest.raises(SpecError, match="batch axis must be 1"):
        ExportSpec.from_dict(spec_with(shape=[4, 5, 3]))
    with pytest.raises(SpecError, match="plain identifier"):
        ExportSpec.from_dict(spec_with(name="input:0"))
    with pytest.raises(SpecError, match="reordering"):
        ExportSpec.from_dict(spec_with(module_layout="NCX"))
    with pytest.raises(SpecError, match="normalisation"):  # the manifest validator's own message comes through
        ExportSpec.from_dict(spec_with(normalisation={"kind": "standard", "mean": [0, 0, 0], "std": [1, 0, 1]}))
    with pytest.raises(SpecError, match="unknown gate"):
        Gates.from_dict({"int8_rmse": 0.1})


def test_calibration_checks(tmp_path):
    spec = ExportSpec.from_dict(SPEC)
    good = np.random.default_rng(0).normal(size=(40, 5, 3)).astype(np.float32)
    assert len(load_samples(good, spec, min_samples=40)) == 40
    with pytest.raises(CalibrationError, match=r"expected samples of shape \(N, 5, 3\).*got \(40, 3, 5\)"):
        load_samples(np.transpose(good, (0, 2, 1)), spec)
    bad = good.copy()
    bad[7, 2, 1] = np.nan
    bad[9, 0, 0] = np.inf
    with pytest.raises(CalibrationError, match="2 of 40 samples hold NaN or inf \\(first at sample 7\\)"):
        load_samples(bad, spec)
    with pytest.raises(CalibrationError, match="40 samples, need at least 100"):
        load_samples(good, spec, min_samples=100)
    with pytest.raises(CalibrationError, match="no samples for input"):
        load_samples({"other": good}, spec)
    np.save(tmp_path / "objects.npy", np.array([good, "x"], dtype=object), allow_pickle=True)
    with pytest.raises(CalibrationError, match="without pickle"):
        load_samples(tmp_path / "objects.npy", spec)
    with pytest.raises(CalibrationError, match="does not exist"):
        load_samples(tmp_path / "missing.npz", spec)


def test_npz_with_labels_and_tail_split(tmp_path):
    data = copy.deepcopy(SPEC)
    data["model"]["task"] = "classification"
    data["outputs"][0]["class_labels"] = ["a", "b"]
    spec = ExportSpec.from_dict(data)
    x = np.arange(50 * 15, dtype=np.float32).reshape(50, 5, 3)
    np.savez(tmp_path / "c.npz", sequence=x, labels=np.arange(50) % 2)
    samples = load_samples(tmp_path / "c.npz", spec)
    calib, evalset = samples.split_tail(0.2)
    assert len(calib) == 40 and len(evalset) == 10
    np.testing.assert_array_equal(evalset.inputs["sequence"], x[40:])  # the tail, not a random draw
    np.savez(tmp_path / "bad.npz", sequence=x, labels=np.arange(50))
    with pytest.raises(CalibrationError, match="class indices in 0..1"):
        load_samples(tmp_path / "bad.npz", spec)


def test_parquet_by_feature_columns_and_by_list_column(tmp_path):
    pa = pytest.importorskip("pyarrow")
    pq = pytest.importorskip("pyarrow.parquet")
    flat = ExportSpec.from_dict({
        "model": {"name": "m", "version": "1"},
        "inputs": [{"name": "features", "shape": [1, 2], "feature_names": ["speed_mps", "torque_nm"]}],
        "outputs": [{"name": "y", "shape": [1, 1]}],
    })
    pq.write_table(pa.table({"torque_nm": [1.0, 2.0, 3.0], "speed_mps": [10.0, 20.0, 30.0]}), tmp_path / "f.parquet")
    got = load_samples(tmp_path / "f.parquet", flat).inputs["features"]
    np.testing.assert_array_equal(got, [[10, 1], [20, 2], [30, 3]])  # ordered by feature_names, not by file
    seq = ExportSpec.from_dict(SPEC)
    rows = np.random.default_rng(1).normal(size=(4, 15))
    pq.write_table(pa.table({"sequence": [list(r) for r in rows]}), tmp_path / "s.parquet")
    np.testing.assert_allclose(load_samples(tmp_path / "s.parquet", seq).inputs["sequence"], rows.reshape(4, 5, 3), rtol=1e-6)
    pq.write_table(pa.table({"nope": [1.0]}), tmp_path / "n.parquet")
    with pytest.raises(CalibrationError, match="no data for input 'features'"):
        load_samples(tmp_path / "n.parquet", flat)
