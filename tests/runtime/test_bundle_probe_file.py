"""The bundle's probe file is loaded without unpickling, and anything else in it is a BundleError.

Found by mutation testing: ``allow_pickle=True`` in ``Bundle.probe()`` survived every test, and a probe
holding an object array raised numpy's bare ValueError instead of the project's error."""

from __future__ import annotations

import io

import numpy as np
import pytest

from edge.bundle import read_bundle, write_bundle
from edge.errors import BundleError
from tests.runtime.test_bundle import small_manifest


def _bundle_with_probe(tmp_path, probe_bytes: bytes):
    manifest = small_manifest(probe={"file": "probe.npz"})
    manifest["artifacts"].append({"file": "probe.npz", "role": "probe", "format": "npz"})
    return read_bundle(write_bundle(tmp_path / "p.edgebundle", manifest,
                                    {"model.onnx": b"x", "probe.npz": probe_bytes}))


def _npz(**arrays) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def test_plain_arrays_load(tmp_path):
    probe = _bundle_with_probe(tmp_path, _npz(**{"inputs/x": np.arange(3.0)})).probe()
    assert list(probe) == ["inputs/x"]
    np.testing.assert_array_equal(probe["inputs/x"], np.arange(3.0))


@pytest.mark.parametrize("probe_bytes", [
    _npz(**{"inputs/x": np.array([{"os": "system"}], dtype=object)}),  # would need unpickling
    b"\x80\x04K\x01.",  # a bare pickle, not an .npz
    _npz(**{"inputs/x": np.arange(3.0)})[:40],  # a torn zip
], ids=["object-array", "pickle", "torn-zip"])
def test_a_probe_that_needs_unpickling_or_is_torn_is_a_bundle_error(tmp_path, probe_bytes):
    bundle = _bundle_with_probe(tmp_path, probe_bytes)
    with pytest.raises(BundleError):  # numpy's own ValueError is not one
        bundle.probe()


def test_a_bundle_without_a_probe_has_none_and_no_file_by_that_name(tmp_path):
    bundle = read_bundle(write_bundle(tmp_path / "n.edgebundle", small_manifest(), {"model.onnx": b"x"}))
    assert bundle.probe() is None
    assert bundle.file("model.onnx") == b"x"
    with pytest.raises(BundleError, match="bundle has no file 'probe.npz'"):
        bundle.file("probe.npz")
