"""The model families, and the unrolled export form of the recurrent models against torch's own cells."""

from __future__ import annotations

import io
from collections import Counter

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

from export.models.cnn import mobilenet_v2_angle, tiny_cnn  # noqa: E402
from export.models.mlp import MLP, brake_pressure_mlp, roll_sideslip_mlp  # noqa: E402
from export.models.recurrent import GRUClassifier, LSTMRegressor, hybrid_lstm, traction_gru  # noqa: E402


def _randomise(module: torch.nn.Module, seed: int) -> None:
    """Non-trivial weights and biases, so every gate and bias path matters."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(torch.randn(p.shape, generator=gen) * 0.4)


def _assert_export_form_matches(model, weight_seed: int, x_shape: tuple[int, int, int], x_seed: int) -> None:
    """The export form (unrolled cells) gives the torch module's outputs on random weights and inputs."""
    model = model.eval()
    _randomise(model, weight_seed)
    x = torch.randn(*x_shape, generator=torch.Generator().manual_seed(x_seed)) * 2
    with torch.no_grad():
        ref = model(x)
        got = model.export_form()(x)
    assert torch.max(torch.abs(got - ref)).item() < 1e-5


@pytest.mark.parametrize("layers", [1, 2])
def test_unrolled_gru_matches_torch_gru(layers):
    _assert_export_form_matches(GRUClassifier(n_features=5, window=12, hidden=7, n_classes=3, layers=layers), 1,
                                (16, 12, 5), 2)


def test_unrolled_lstm_matches_torch_lstm():
    _assert_export_form_matches(LSTMRegressor(n_features=4, window=15, hidden=6, layers=2, fc=5, n_outputs=2,
                                              dropout_p=0.3), 3, (16, 15, 4), 4)


def test_export_form_is_a_copy_of_the_trained_weights():
    model = traction_gru(n_features=3, window=4, hidden=5, n_classes=2).eval()
    form = model.export_form()
    with torch.no_grad():
        model.head.bias.add_(10.0)  # changing the trained module later must not leak into an old export form
    x = torch.zeros(1, 4, 3)
    with torch.no_grad():
        assert not torch.allclose(form(x), model(x))


def _onnx(module, x, name):
    buf = io.BytesIO()
    torch.onnx.export(module, (x,), buf, input_names=[name], output_names=["y"], opset_version=17, dynamo=False)
    return buf.getvalue()


@pytest.mark.parametrize("kind", ["gru", "lstm"])
def test_unrolled_onnx_graph_has_only_basic_ops_and_matches_the_trained_module(kind):
    if kind == "gru":
        model = traction_gru(n_features=6, window=10, hidden=8, n_classes=3, layers=2).eval()
    else:
        model = hybrid_lstm(n_features=6, window=10, hidden=8, fc=4).eval()
    _randomise(model, 5)
    x = torch.randn(1, 10, 6)
    blob = _onnx(model.export_form(), x, "sequence")
    ops = Counter(n.op_type for n in onnx.load_from_string(blob).graph.node)
    assert not {"GRU", "LSTM", "RNN", "Loop", "Scan", "Gather"} & set(ops), ops
    assert {"Sigmoid", "Tanh", "Mul", "Add"} <= set(ops)
    session = ort.InferenceSession(blob, providers=["CPUExecutionProvider"])
    xs = np.random.default_rng(6).normal(size=(20, 1, 10, 6)).astype(np.float32)
    with torch.no_grad():
        for sample in xs:
            ref = model(torch.from_numpy(sample)).numpy()  # torch's own nn.GRU / nn.LSTM
            got = session.run(None, {"sequence": sample})[0]
            np.testing.assert_allclose(got, ref, atol=2e-5, rtol=1e-4)


def test_mlp_families_have_the_published_sizes():
    widths = [m.out_features for m in roll_sideslip_mlp().modules() if isinstance(m, torch.nn.Linear)]
    assert widths == [30, 60, 90, 180, 90, 2]
    brake = brake_pressure_mlp(in_features=18)
    assert [m.out_features for m in brake.modules() if isinstance(m, torch.nn.Linear)] == [60, 40, 20, 1]
    assert sum(isinstance(m, torch.nn.Dropout) for m in brake.modules()) == 4  # input + 3 hidden
    brake.eval()
    x = torch.randn(4, 18)
    with torch.no_grad():
        assert torch.equal(brake(x), brake(x))  # dropout inactive in eval
    with pytest.raises(ValueError):
        MLP(6, (0,), 2)


def test_cnn_takes_nchw_frames_and_folds_batchnorm_on_export():
    model = mobilenet_v2_angle(input_size=64, width_mult=0.35).eval()
    with torch.no_grad():
        assert model(torch.zeros(2, 3, 64, 64)).shape == (2, 1)
    with pytest.raises(ValueError):
        mobilenet_v2_angle(input_size=50)
    small = tiny_cnn().eval()
    ops = Counter(n.op_type for n in onnx.load_from_string(_onnx(small, torch.zeros(1, 3, 32, 32), "image")).graph.node)
    assert "BatchNormalization" not in ops and ops["Conv"] >= 9
