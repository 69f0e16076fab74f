"""``edge probe``: replays a bundle's probe on every artifact this CPU runs; exit 1 when one misses."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest

from edge.bundle import read_bundle, write_bundle
from edge.cli import main

pytest.importorskip("onnxruntime")
pytest.importorskip("ai_edge_litert")

SHIPPED = Path(__file__).resolve().parents[2] / "models" / "brake_pressure.edgebundle"


def _with_probe_outputs_moved(src: Path, dst: Path, artifact: str, delta: float) -> Path:
    bundle = read_bundle(src)
    probe = bundle.probe()
    key = next(k for k in probe if k.startswith(f"outputs/{artifact}/"))
    probe[key] = probe[key] + delta
    buf = io.BytesIO()
    np.savez(buf, **probe)
    files = {name: bundle.file(name) for name in bundle.files}
    files[bundle.manifest.probe_file] = buf.getvalue()
    return write_bundle(dst, bundle.manifest.to_dict(), files)


def test_every_artifact_of_a_shipped_bundle_replays_its_probe(capsys):
    assert main(["probe", str(SHIPPED)]) == 0
    out = capsys.readouterr().out
    assert out.startswith("this CPU: ")
    assert [line.split()[0] for line in out.splitlines()[1:]] == ["ok"] * 4


def test_an_artifact_off_its_export_answers_fails_and_says_which(tmp_path, capsys):
    moved = _with_probe_outputs_moved(SHIPPED, tmp_path / "moved.edgebundle", "model_int8.onnx", 0.5)
    assert main(["probe", str(moved)]) == 1
    lines = capsys.readouterr().out.splitlines()[1:]
    failed = [line for line in lines if line.startswith("FAIL")]
    assert len(failed) == 1 and "model_int8.onnx" in failed[0] and "export measured on" in failed[0]
    assert main(["probe", str(moved), "--artifact", "model_int8.tflite"]) == 0
