"""End to end: the three model kinds export to bundles that edge.runtime loads and runs within the
gates, every TFLite op integer; bad input and converter failures write nothing.

Each check below is made independently of the export code: the TFLite ops are read back from the
flatbuffer here, and parity is recomputed here through ``edge.runtime.load`` against the torch module.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("onnx2tf")
pytest.importorskip("ai_edge_litert")

import edge.runtime  # noqa: E402
from edge.bundle import read_bundle  # noqa: E402
from edge.errors import UnavailableError  # noqa: E402
from export import ExportOptions, export_bundle  # noqa: E402
from export.errors import CalibrationError, ParityGateError, SpecError, StageError, TraceError  # noqa: E402
from tests.export.conftest import torch_reference  # noqa: E402

MODEL_FILES = {"model.onnx", "model_int8.onnx", "model_fp32.tflite", "model_int8.tflite"}


def assert_full_integer(tflite_bytes: bytes) -> list[str]:
    """Every op's operands and results int8 (int32 for biases/shape operands), int8 I/O."""
    from ai_edge_litert.interpreter import Interpreter, OpResolverType

    it = Interpreter(model_content=tflite_bytes,
                     experimental_op_resolver_type=OpResolverType.BUILTIN_WITHOUT_DEFAULT_DELEGATES)
    it.allocate_tensors()
    ops = it._get_ops_details()
    assert ops
    for op in ops:
        types = {np.dtype(t) for t in list(op["operand_types"]) + list(op["result_types"])}
        assert types <= {np.dtype(np.int8), np.dtype(np.int32)}, (op["op_name"], types)
    for d in it.get_input_details() + it.get_output_details():
        assert d["dtype"] == np.int8, d
    return [op["op_name"] for op in ops]


def run_all(model, x: np.ndarray) -> np.ndarray:
    return np.concatenate([np.array(model(x[i:i + 1])) for i in range(len(x))])


def check_bundle(path: Path, task, eval_x: np.ndarray, int8_rmse_rel: float = 0.05) -> dict:
    """Load every artifact through the runtime and hold it to the gates against torch."""
    bundle = read_bundle(path)
    manifest = bundle.manifest.raw
    files = {a["file"] for a in manifest["artifacts"]}
    assert MODEL_FILES <= files and "probe.npz" in files
    ref = torch_reference(task, eval_x)
    classification = manifest["model"]["task"] == "classification"
    for art in manifest["artifacts"]:
        if art["role"] != "model":
            continue
        assert art["size_bytes"] > 0 and art["macs"] > 0 and art["op_total"] == sum(art["ops"].values())
        model = edge.runtime.load(path, artifact=art["file"], num_threads=1)
        pred = run_all(model, eval_x)
        if classification:
            agreement = np.mean(pred.argmax(1) == ref.argmax(1))
            assert agreement >= (0.95 if art["precision"] == "int8" else 0.995), (art["file"], agreement)
        else:  # the gates' default basis: the output's normalisation scale (the targets' std)
            rmse = np.sqrt(np.mean((pred - ref) ** 2, axis=0))
            scale = np.asarray(task.spec["outputs"][0]["normalisation"]["std"])
            limit = (int8_rmse_rel if art["precision"] == "int8" else 1e-3) * scale
            assert np.all(rmse <= limit), (art["file"], rmse, limit)
        assert manifest["parity"]["artifacts"][art["file"]]  # recorded at export
    assert_full_integer(bundle.file("model_int8.tflite"))
    # The probe replays through the runtime within its recorded tolerance.
    probe = bundle.probe()
    tol = manifest["probe"]["tolerance"]
    name = manifest["inputs"][0]["name"]
    out = manifest["outputs"][0]["name"]
    for file in MODEL_FILES:
        model = edge.runtime.load(path, artifact=file, num_threads=1)
        got = run_all(model, probe[f"inputs/{name}"])
        assert np.max(np.abs(got - probe[f"outputs/{file}/{out}"])) <= tol[file][out]
    return manifest


def test_mlp_exports_from_the_command_line(mlp, tmp_path, capsys):
    from safetensors.torch import save_file

    from edge.cli import main

    save_file(mlp.module.state_dict(), tmp_path / "w.safetensors")
    (tmp_path / "spec.json").write_text(json.dumps(mlp.spec))
    np.savez(tmp_path / "calib.npz", features=mlp.x)
    out = tmp_path / "models" / "mlp.edgebundle"
    from edge.bundle import generate_signing_key

    generate_signing_key(tmp_path / "key.pem", tmp_path / "key.pub")
    rc = main(["export", "export.models.mlp:tiny_mlp", "--factory-kwargs", '{"hidden": 16}',
               "--weights", str(tmp_path / "w.safetensors"), "--spec", str(tmp_path / "spec.json"),
               "--calibration", str(tmp_path / "calib.npz"), "--out", str(out), "--json",
               "--sign", str(tmp_path / "key.pem")])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    summary = json.loads(captured.out)
    assert summary["ok"] and summary["bundle"] == str(out)
    assert [s["name"] for s in summary["stages"]] == ["onnx", "onnx_int8", "tflite", "edgetpu", "parity", "bundle"]
    assert "[tflite] done" in captured.err  # progress per stage on stderr
    manifest = check_bundle(out, mlp, mlp.x[-64:])
    assert read_bundle(out, trusted_keys=[tmp_path / "key.pub"]).signed_by  # --sign produced a verifiable bundle
    prov = manifest["provenance"]
    assert prov["command"].startswith("edge export export.models.mlp:tiny_mlp") and prov["weights"]["sha256"]
    assert manifest["parity"]["evaluation"]["samples"] == 64  # the tail held back from calibration
    assert {a["file"]: a["tensor_map"]["inputs"][0]["perm"] for a in manifest["artifacts"] if a["role"] == "model"} == \
        dict.fromkeys(MODEL_FILES)
    assert manifest["artifacts"][3]["edgetpu"]["compatible"] is True
    assert sorted(p.name for p in out.parent.iterdir()) == ["mlp.edgebundle"]  # no temporary left behind


@pytest.mark.slow
def test_gru_over_a_fixed_window_reaches_full_int8(gru, gru_bundle):
    manifest = check_bundle(gru_bundle.path, gru, gru.x[-48:])
    form = manifest["parity"]["export_form"]
    assert form["form"] == "UnrolledRecurrent" and form["max_abs_model_units"]["logits"] < 1e-4
    onnx_ops = manifest["artifacts"][0]["ops"]
    assert "GRU" not in onnx_ops and "Gather" not in onnx_ops
    tfl = read_bundle(gru_bundle.path).manifest.artifact("model_int8.tflite").raw
    assert {"FULLY_CONNECTED", "LOGISTIC", "TANH", "MUL"} <= set(tfl["ops"])
    assert tfl["tensor_map"]["inputs"][0]["perm"] is None  # (batch, time, features) kept as it is
    parity = manifest["parity"]["artifacts"]["model_int8.tflite"]["logits"]
    assert parity["f1_against"] == "labels" and "f1_delta" in parity


@pytest.mark.slow
def test_cnn_takes_nhwc_frames_on_every_artifact(cnn, cnn_bundle):
    manifest = check_bundle(cnn_bundle.path, cnn, cnn.x[-32:])
    perms = {a["file"]: a["tensor_map"]["inputs"][0]["perm"] for a in manifest["artifacts"] if a["role"] == "model"}
    assert perms == {"model.onnx": [0, 3, 1, 2], "model_int8.onnx": [0, 3, 1, 2],
                     "model_fp32.tflite": None, "model_int8.tflite": None}
    tfl = read_bundle(cnn_bundle.path).manifest.artifact("model_int8.tflite").raw
    assert tfl["ops"]["CONV_2D"] >= 9 and tfl["ops"]["DEPTHWISE_CONV_2D"] >= 4
    assert tfl["macs"] == manifest["artifacts"][0]["macs"]  # same network, same count either way


@pytest.mark.slow
def test_corrupted_calibration_fails_the_gate_and_writes_nothing(mlp, tmp_path):
    # Calibration scaled down 50x around the mean: the int8 ranges then clip every real input.
    mean = mlp.x.mean(axis=0)
    corrupted = (mlp.x[:200] - mean) / 50 + mean
    out = tmp_path / "m.edgebundle"
    with pytest.raises(ParityGateError) as info:
        export_bundle(mlp.module, mlp.spec, corrupted, out, evaluation=mlp.x[200:])
    message = str(info.value)
    assert "no bundle written" in message and "calibration data" in message and "int16" in message
    assert any(f["artifact"] == "model_int8.tflite" for f in info.value.failures)
    assert "model_int8.tflite: output state[" in message  # names the artifact, the output and its column
    assert "lie outside it" in message  # the evaluation inputs fall outside the squeezed calibration range
    assert not out.exists()
    leftovers = sorted(p.name for p in tmp_path.iterdir())
    assert leftovers == ["m.edgebundle.export-logs"]  # logs kept, no half bundle, no temporary
    assert (tmp_path / "m.edgebundle.export-logs" / "tflite.log").exists()


def test_bad_calibration_fails_before_any_work(mlp, tmp_path):
    out = tmp_path / "m.edgebundle"
    x = mlp.x.copy()
    x[3, 2] = np.nan
    with pytest.raises(CalibrationError, match="NaN"):
        export_bundle(mlp.module, mlp.spec, x, out)
    with pytest.raises(CalibrationError, match=r"expected samples of shape \(N, 6\)"):
        export_bundle(mlp.module, mlp.spec, mlp.x[:, :5], out)
    with pytest.raises(CalibrationError, match="need at least 48"):
        export_bundle(mlp.module, mlp.spec, mlp.x[:20], out)
    assert list(tmp_path.iterdir()) == []


def test_untraceable_module_is_a_trace_error(mlp, tmp_path):
    import torch

    class Untraceable(torch.nn.Module):  # a lookup-table binning: aten::searchsorted has no ONNX form
        def __init__(self):
            super().__init__()
            self.inner = mlp.module
            self.register_buffer("edges", torch.linspace(-3, 3, 7))

        def forward(self, features):
            bins = torch.searchsorted(self.edges, features.contiguous()).float()
            return self.inner(bins)

    out = tmp_path / "m.edgebundle"
    with pytest.raises(TraceError, match="could not trace Untraceable"):
        export_bundle(Untraceable(), mlp.spec, mlp.x, out)
    assert not out.exists()


def test_output_count_mismatch_is_a_spec_error(mlp, tmp_path):
    import torch

    class TwoHeads(torch.nn.Module):
        def forward(self, features):
            return features[:, :2], features[:, 2:4]

    with pytest.raises(SpecError, match="returns 2 output"):
        export_bundle(TwoHeads(), mlp.spec, mlp.x, tmp_path / "m.edgebundle")

    class Scalar(torch.nn.Module):
        def forward(self, features):
            return float(features.sum())

    with pytest.raises(TraceError, match="must return"):
        export_bundle(Scalar(), mlp.spec, mlp.x, tmp_path / "m.edgebundle")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.edgebundle.export-logs"]  # no bundle, no temporary


def test_converter_crash_names_the_stage_and_keeps_its_log(mlp, tmp_path, monkeypatch):
    import onnx2tf

    def crashing_convert(**kwargs):  # what onnx2tf does on an unsupported graph: log, then sys.exit(1)
        print("onnx2tf: ERROR: The trace log is below. (simulated converter failure)")
        sys.exit(1)

    monkeypatch.setattr(onnx2tf, "convert", crashing_convert)
    out = tmp_path / "m.edgebundle"
    with pytest.raises(StageError) as info:
        export_bundle(mlp.module, mlp.spec, mlp.x, out)
    assert info.value.stage == "tflite" and "exited (code 1)" in str(info.value)
    kept = tmp_path / "m.edgebundle.export-logs" / "tflite.log"
    assert info.value.log_path.name == "tflite.log" and kept.exists()
    assert "simulated converter failure" in kept.read_text()
    assert not out.exists()


def test_missing_converter_names_the_extra(mlp, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "onnx2tf", None)  # import onnx2tf now raises ImportError
    with pytest.raises(UnavailableError, match=r"edge-robotics\[export\]"):
        export_bundle(mlp.module, mlp.spec, mlp.x, tmp_path / "m.edgebundle", options=ExportOptions())
    assert not (tmp_path / "m.edgebundle").exists()


def test_cli_json_reports_the_error_and_writes_nothing(mlp, tmp_path, capsys):
    from edge.cli import main

    (tmp_path / "spec.json").write_text(json.dumps(mlp.spec))
    bad = mlp.x.copy()
    bad[5, 1] = np.inf
    np.save(tmp_path / "calib.npy", bad)
    out = tmp_path / "m.edgebundle"
    rc = main(["export", "export.models.mlp:tiny_mlp", "--spec", str(tmp_path / "spec.json"),
               "--calibration", str(tmp_path / "calib.npy"), "--out", str(out), "--json"])
    captured = capsys.readouterr()
    assert rc == 1
    error = json.loads(captured.out)
    assert error["ok"] is False and error["type"] == "CalibrationError" and "NaN or inf" in error["error"]
    assert not out.exists()
    rc = main(["export", "export.models.mlp:tiny_mlp", "--spec", str(tmp_path / "spec.json"), "--calibration",
               str(tmp_path / "calib.npy"), "--out", str(out), "--gate", "int8_rmse_rel"])
    assert rc == 1 and "expected KEY=VALUE" in capsys.readouterr().err
