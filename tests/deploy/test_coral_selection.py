"""Coral selection: the EdgeTPU artifact with the delegate when both are there, else the CPU INT8
artifact with a clear message. The delegate loader is injected: a real TFLite external-delegate plugin
(tests/deploy/data/passthrough_delegate.c, compiled here) loaded through edge's own EdgeTPU loader and
TFLite's load_delegate, so the interpreter really builds the graph with it, or a library that is missing,
which is what a Pi without libedgetpu answers."""

from __future__ import annotations

import ctypes
import io
import logging
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

import edge.runtime as rt
from edge.bundle import write_bundle
from edge.deploy.reload import ModelReloader, probe_check
from edge.errors import BundleError
from edge.runtime.backends import load_edgetpu_delegate
from tests.model_factory import make_mlp, mlp_manifest, mlp_tflite

DATA = Path(__file__).parent / "data"
TPU_FILE = "model_int8_edgetpu.tflite"


@pytest.fixture(scope="session")
def delegate_library(tmp_path_factory) -> Path:
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("no C compiler to build the pass-through TFLite delegate")
    out = tmp_path_factory.mktemp("delegate") / "libpassthrough_delegate.so"
    subprocess.run([cc, "-shared", "-fPIC", "-O2", "-o", str(out), str(DATA / "passthrough_delegate.c")], check=True)
    return out


@pytest.fixture(scope="session")
def coral_bundles(tmp_path_factory):
    """``both``: INT8 TFLite + an EdgeTPU artifact (+ probe of the CPU artifact); ``cpu_only``: no EdgeTPU artifact."""
    pytest.importorskip("tensorflow")
    d = tmp_path_factory.mktemp("coral")
    mlp = make_mlp(seed=5)
    int8 = mlp_tflite(mlp, int8=True)
    files = {"model_int8.tflite": int8}
    manifest = mlp_manifest(mlp, files)
    cpu_only = write_bundle(d / "cpu_only.edgebundle", manifest, files)
    # The probe: what the CPU INT8 artifact gives (as export records it); the EdgeTPU artifact has none of its own.
    xs = mlp.sample_inputs(8, np.random.default_rng(3))
    with rt.load(cpu_only, backend="tflite") as cpu:
        expected = np.concatenate([np.asarray(cpu(x[None])).copy() for x in xs])
    buf = io.BytesIO()
    np.savez(buf, **{"inputs/features": xs, "outputs/model_int8.tflite/state": expected})
    tpu_art = dict(next(a for a in manifest["artifacts"] if a["file"] == "model_int8.tflite"), file=TPU_FILE, target="edgetpu")
    both_manifest = dict(manifest, artifacts=[*manifest["artifacts"], tpu_art,
                                              {"file": "probe.npz", "role": "probe", "format": "npz"}],
                         probe={"file": "probe.npz", "samples": 8})
    # The same flatbuffer stands in for the compiled one: the pass-through delegate runs it on the CPU.
    both = write_bundle(d / "both.edgebundle", both_manifest, {**files, TPU_FILE: int8, "probe.npz": buf.getvalue()})
    return {"both": both, "cpu_only": cpu_only, "mlp": mlp, "xs": xs, "expected": expected}


def _counter(library: Path, name: str) -> int:
    return ctypes.c_int.in_dll(ctypes.CDLL(str(library)), name).value


def _outputs(model, xs) -> np.ndarray:
    return np.concatenate([np.asarray(model(x[None])).copy() for x in xs])


@pytest.mark.parametrize("backend", ["auto", "edgetpu"])
def test_edgetpu_artifact_runs_with_the_delegate_when_it_loads(backend, coral_bundles, delegate_library):
    prepared = _counter(delegate_library, "edge_test_prepared")
    loader = lambda: load_edgetpu_delegate(library=str(delegate_library))  # noqa: E731
    with rt.load(coral_bundles["both"], backend=backend, delegate_loader=loader) as model:
        assert model.selection.backend == "edgetpu" and model.selection.artifact == TPU_FILE
        assert "EdgeTPU delegate" in model.selection.reason
        assert _counter(delegate_library, "edge_test_prepared") == prepared + 1  # the interpreter used it
        np.testing.assert_array_equal(_outputs(model, coral_bundles["xs"]), coral_bundles["expected"])


def test_auto_falls_back_to_the_cpu_int8_artifact_and_says_why(coral_bundles, caplog):
    missing = lambda: load_edgetpu_delegate(library="libedgetpu-not-installed.so.1")  # noqa: E731
    with caplog.at_level(logging.WARNING, logger="edge.runtime"):
        model = rt.load(coral_bundles["both"], delegate_loader=missing)
    with model:
        assert model.selection.backend == "tflite" and model.selection.artifact == "model_int8.tflite"
        assert "skipped edgetpu on model_int8_edgetpu.tflite" in model.selection.reason
        assert "libedgetpu1-std" in model.selection.reason and "plugdev" in model.selection.reason
        np.testing.assert_array_equal(_outputs(model, coral_bundles["xs"]), coral_bundles["expected"])
    assert any("falling back to tflite on model_int8.tflite" in r.getMessage() for r in caplog.records)


def test_a_coral_configured_device_runs_a_bundle_without_edgetpu_artifact(coral_bundles, delegate_library, caplog):
    loader = lambda: load_edgetpu_delegate(library=str(delegate_library))  # noqa: E731
    with pytest.raises(BundleError, match="no EdgeTPU artifact"):
        rt.load(coral_bundles["cpu_only"], backend="edgetpu", delegate_loader=loader)
    with caplog.at_level(logging.WARNING, logger="edge.runtime"):
        model = rt.load(coral_bundles["cpu_only"], backend="edgetpu", allow_cpu_fallback=True, delegate_loader=loader)
    with model:
        assert model.selection.backend == "tflite" and model.selection.artifact == "model_int8.tflite"
        assert "the bundle has no EdgeTPU artifact" in model.selection.reason
    assert any("has no EdgeTPU artifact; running model_int8.tflite on the CPU" in r.getMessage() for r in caplog.records)


def test_hot_reload_keeps_the_coral_choice_and_probes_the_edgetpu_model(tmp_path, coral_bundles, delegate_library):
    from edge.deploy.flash import flash
    from hil_sim.clock import SimClock

    flash(coral_bundles["both"], tmp_path / "dev")
    loader = lambda: load_edgetpu_delegate(library=str(delegate_library))  # noqa: E731
    with ModelReloader(tmp_path / "dev", clock=SimClock(), delegate_loader=loader) as reloader:
        assert reloader.model.selection.backend == "edgetpu"
        result = probe_check(reloader.model)
        assert result.passed and result.artifact == "model_int8.tflite" and "no expected outputs of its own" in result.note
