"""Fixed-window recurrent models (GRU, LSTM) and their unrolled export forms.

An ONNX ``GRU``/``LSTM`` node does not survive onnx2tf reliably (dynamic initial state, NCW/NWC
transposes, split errors), and TFLite's fused recurrent kernels do not quantise to full INT8. So
each model here has ``export_form()``: a module that computes exactly the same function over the
fixed window with basic ops only — one ``Linear`` per gate (MatMul + Add), ``sigmoid``, ``tanh``,
``mul``, ``add``, ``sub`` — unrolled over the ``window`` time steps, with the zero initial state
folded into the biases of step 0. It shares the trained parameters (copied at the time of the call).

Input layout is (batch, time, features) everywhere (``NTC`` in the manifest).

Example::

    model = traction_gru(n_features=29, window=20, hidden=64, n_classes=4)
    logits = model(torch.zeros(1, 20, 29))                 # nn.GRU inside
    same = model.export_form()(torch.zeros(1, 20, 29))     # basic ops only, same numbers
"""

from __future__ import annotations

import torch
from torch import nn

# --------------------------------------------------------------------------------------------------
# Unrolled cells (basic ops only)
# --------------------------------------------------------------------------------------------------


def _linear(weight: torch.Tensor, bias: torch.Tensor | None) -> nn.Linear:
    layer = nn.Linear(weight.shape[1], weight.shape[0], bias=bias is not None)
    with torch.no_grad():
        layer.weight.copy_(weight)
        if bias is not None:
            layer.bias.copy_(bias)
    return layer


class _UnrolledGRULayer(nn.Module):
    """One GRU layer as per-gate linear maps. PyTorch's gate order in ``weight_ih`` is (r, z, n)::

        r = σ(W_ir x + b_ir + W_hr h + b_hr)
        z = σ(W_iz x + b_iz + W_hz h + b_hz)
        n = tanh(W_in x + b_in + r ⊙ (W_hn h + b_hn))
        h' = (1 − z) ⊙ n + z ⊙ h  =  n + z ⊙ (h − n)
    """

    def __init__(self, gru: nn.GRU, layer: int) -> None:
        super().__init__()
        w_ih = getattr(gru, f"weight_ih_l{layer}").detach()
        w_hh = getattr(gru, f"weight_hh_l{layer}").detach()
        b_ih = getattr(gru, f"bias_ih_l{layer}", None)
        b_hh = getattr(gru, f"bias_hh_l{layer}", None)
        hidden = gru.hidden_size
        zeros = torch.zeros(3 * hidden)
        b_ih = b_ih.detach() if b_ih is not None else zeros
        b_hh = b_hh.detach() if b_hh is not None else zeros
        sl = [slice(i * hidden, (i + 1) * hidden) for i in range(3)]
        # Input and hidden biases of r and z add up, so each gate keeps one bias (on its input map).
        self.x_r = _linear(w_ih[sl[0]], b_ih[sl[0]] + b_hh[sl[0]])
        self.x_z = _linear(w_ih[sl[1]], b_ih[sl[1]] + b_hh[sl[1]])
        self.x_n = _linear(w_ih[sl[2]], b_ih[sl[2]])
        self.h_r = _linear(w_hh[sl[0]], None)
        self.h_z = _linear(w_hh[sl[1]], None)
        self.h_n = _linear(w_hh[sl[2]], b_hh[sl[2]])
        # With h0 = 0, W_hn h + b_hn is just b_hn at step 0: a constant, no matmul.
        self.register_buffer("b_hn", b_hh[sl[2]].clone().reshape(1, hidden))

    def forward(self, steps: list[torch.Tensor]) -> list[torch.Tensor]:
        out = []
        h = None
        for x in steps:
            if h is None:
                r = torch.sigmoid(self.x_r(x))
                z = torch.sigmoid(self.x_z(x))
                n = torch.tanh(self.x_n(x) + r * self.b_hn)
                h = n - z * n  # h0 = 0
            else:
                r = torch.sigmoid(self.x_r(x) + self.h_r(h))
                z = torch.sigmoid(self.x_z(x) + self.h_z(h))
                n = torch.tanh(self.x_n(x) + r * self.h_n(h))
                h = n + z * (h - n)
            out.append(h)
        return out


class _UnrolledLSTMLayer(nn.Module):
    """One LSTM layer as per-gate linear maps. PyTorch's gate order in ``weight_ih`` is (i, f, g, o)::

        i = σ(W_ii x + W_hi h + b_i)   f = σ(W_if x + W_hf h + b_f)
        g = tanh(W_ig x + W_hg h + b_g) o = σ(W_io x + W_ho h + b_o)
        c' = f ⊙ c + i ⊙ g             h' = o ⊙ tanh(c')
    """

    def __init__(self, lstm: nn.LSTM, layer: int) -> None:
        super().__init__()
        if getattr(lstm, "proj_size", 0):
            raise ValueError("LSTM with proj_size is not supported by the unrolled export form")
        w_ih = getattr(lstm, f"weight_ih_l{layer}").detach()
        w_hh = getattr(lstm, f"weight_hh_l{layer}").detach()
        hidden = lstm.hidden_size
        zeros = torch.zeros(4 * hidden)
        b_ih = getattr(lstm, f"bias_ih_l{layer}", None)
        b_hh = getattr(lstm, f"bias_hh_l{layer}", None)
        bias = (b_ih.detach() if b_ih is not None else zeros) + (b_hh.detach() if b_hh is not None else zeros)
        sl = [slice(k * hidden, (k + 1) * hidden) for k in range(4)]
        self.x_i, self.x_f, self.x_g, self.x_o = (_linear(w_ih[s], bias[s]) for s in sl)
        self.h_i, self.h_f, self.h_g, self.h_o = (_linear(w_hh[s], None) for s in sl)

    def forward(self, steps: list[torch.Tensor]) -> list[torch.Tensor]:
        out = []
        h = c = None
        for x in steps:
            if h is None:  # h0 = c0 = 0: the hidden maps and f ⊙ c vanish
                i = torch.sigmoid(self.x_i(x))
                g = torch.tanh(self.x_g(x))
                o = torch.sigmoid(self.x_o(x))
                c = i * g
            else:
                i = torch.sigmoid(self.x_i(x) + self.h_i(h))
                f = torch.sigmoid(self.x_f(x) + self.h_f(h))
                g = torch.tanh(self.x_g(x) + self.h_g(h))
                o = torch.sigmoid(self.x_o(x) + self.h_o(h))
                c = f * c + i * g
            h = o * torch.tanh(c)
            out.append(h)
        return out


def _split_steps(x: torch.Tensor, window: int) -> list[torch.Tensor]:
    if not torch.jit.is_tracing() and (x.dim() != 3 or x.shape[1] != window):  # traced shapes are static
        raise ValueError(f"expected input (batch, {window}, features), got {tuple(x.shape)}")
    # One static slice per step, flattened to (batch, features): ONNX Slice + Flatten, which become
    # TFLite STRIDED_SLICE + RESHAPE on int8 tensors (both EdgeTPU ops). Indexing x[:, t, :] would
    # trace to a Gather with an int64 index instead.
    return [torch.flatten(x[:, t:t + 1, :], 1) for t in range(window)]


class UnrolledRecurrent(nn.Module):
    """The export form of a recurrent model: unrolled layers, then the model's own head."""

    def __init__(self, layers: list[nn.Module], head: nn.Module, window: int) -> None:
        super().__init__()
        self.layers = nn.ModuleList(layers)
        self.head = head
        self.window = window

    def forward(self, sequence: torch.Tensor) -> torch.Tensor:
        steps = _split_steps(sequence, self.window)
        for layer in self.layers:
            steps = layer(steps)
        return self.head(steps[-1])


# --------------------------------------------------------------------------------------------------
# Trainable models
# --------------------------------------------------------------------------------------------------


class GRUClassifier(nn.Module):
    """GRU over a fixed window, classifying the window from the last hidden state (logits out).

    ``n_features`` per step, ``window`` steps, ``hidden`` units, ``layers`` stacked GRU layers with
    ``dropout_p`` between them (training only).
    """

    def __init__(self, n_features: int, window: int, hidden: int, n_classes: int, layers: int = 1,
                 dropout_p: float = 0.0) -> None:
        super().__init__()
        self.window = window
        self.gru = nn.GRU(n_features, hidden, num_layers=layers, batch_first=True,
                          dropout=dropout_p if layers > 1 else 0.0)
        self.head = nn.Linear(hidden, n_classes)

    def forward(self, sequence: torch.Tensor) -> torch.Tensor:
        out, _ = self.gru(sequence)
        return self.head(out[:, -1, :])

    def export_form(self) -> UnrolledRecurrent:
        layers = [_UnrolledGRULayer(self.gru, k) for k in range(self.gru.num_layers)]
        return UnrolledRecurrent(layers, _copy_module(self.head), self.window).eval()


class LSTMRegressor(nn.Module):
    """The hybrid estimator's network: stacked LSTM layers with dropout after each, then
    FC -> ReLU -> FC to ``n_outputs`` values from the last step (regression)."""

    def __init__(self, n_features: int, window: int, hidden: int = 64, layers: int = 2, fc: int = 32,
                 n_outputs: int = 1, dropout_p: float = 0.2) -> None:
        super().__init__()
        self.window = window
        self.lstm = nn.LSTM(n_features, hidden, num_layers=layers, batch_first=True,
                            dropout=dropout_p if layers > 1 else 0.0)
        self.dropout = nn.Dropout(dropout_p)
        self.head = nn.Sequential(nn.Linear(hidden, fc), nn.ReLU(), nn.Linear(fc, n_outputs))

    def forward(self, sequence: torch.Tensor) -> torch.Tensor:
        out, _ = self.lstm(sequence)
        return self.head(self.dropout(out[:, -1, :]))

    def export_form(self) -> UnrolledRecurrent:
        layers = [_UnrolledLSTMLayer(self.lstm, k) for k in range(self.lstm.num_layers)]
        return UnrolledRecurrent(layers, _copy_module(self.head), self.window).eval()


def _copy_module(module: nn.Module) -> nn.Module:
    import copy

    return copy.deepcopy(module)


def traction_gru(n_features: int = 29, window: int = 20, hidden: int = 64, n_classes: int = 2,
                 layers: int = 1) -> GRUClassifier:
    """Traction-loss detector: 29 features x 20 steps at 20 Hz -> class logits (no-event / event...)."""
    return GRUClassifier(n_features, window, hidden, n_classes, layers=layers)


def hybrid_lstm(n_features: int = 8, window: int = 50, hidden: int = 96, fc: int = 32, n_outputs: int = 1,
                dropout_p: float = 0.3) -> LSTMRegressor:
    """Cascaded hybrid estimator: physics-model output + sensor signals over a window -> correction.

    Two LSTM layers with dropout after each, FC -> ReLU -> FC(1), as in the hybrid study."""
    return LSTMRegressor(n_features, window, hidden=hidden, layers=2, fc=fc, n_outputs=n_outputs, dropout_p=dropout_p)
