"""Every shipped bundle's every CPU artifact gives its export answers on this machine (its probe),
whatever the CPU's integer kernels: the INT8 ONNX artifacts must not depend on VNNI (issue 14).
``.ci/run`` also runs this file under ``qemu-x86_64 -cpu Haswell`` (AVX2, no AVX-512) and
``.ci/aarch64.sh`` runs ``edge probe`` on emulated Pi 4 and Pi 5 cores."""

from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip("onnxruntime")
pytest.importorskip("ai_edge_litert")

from edge.cli.probe_cmd import probe_bundles  # noqa: E402
from edge.runtime.cpu import kernel_class  # noqa: E402

MODELS = Path(__file__).resolve().parents[2] / "models"
BUNDLES = sorted(MODELS.glob("*.edgebundle"))


def test_there_are_shipped_bundles():
    assert len(BUNDLES) >= 9, BUNDLES


@pytest.mark.parametrize("bundle", BUNDLES, ids=[b.stem for b in BUNDLES])
def test_shipped_bundle_replays_its_probe_on_this_cpu(bundle):
    rows = probe_bundles([str(bundle)])
    assert {r["artifact"] for r in rows} >= {"model.onnx", "model_int8.onnx", "model_fp32.tflite", "model_int8.tflite"}
    failed = [f"{r['artifact']}: {r['max_abs_error']} > {r['tolerance']}" for r in rows if not r["passed"]]
    assert not failed, f"on {kernel_class()}: " + "; ".join(failed)
