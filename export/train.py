"""A small generic training helper for the project's models (full-batch-friendly, CPU, seeded).

Example::

    norm = fit_normalisation(x_train)                     # {"kind": "standard", "mean": [...], "std": [...]}
    model = roll_sideslip_mlp()
    history = fit(model, normalise(x_train, norm), y_train_norm, loss="mse", epochs=50)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


def fit_normalisation(x: np.ndarray, kind: str = "standard", eps: float = 1e-6) -> dict[str, Any]:
    """Per-feature normalisation along the last axis, in the manifest's form."""
    flat = np.asarray(x, dtype=np.float64).reshape(-1, np.shape(x)[-1])
    if kind == "standard":
        return {"kind": "standard", "mean": flat.mean(axis=0).tolist(), "std": np.maximum(flat.std(axis=0), eps).tolist()}
    if kind == "minmax":
        lo, hi = flat.min(axis=0), flat.max(axis=0)
        return {"kind": "minmax", "min": lo.tolist(), "max": np.maximum(hi, lo + eps).tolist()}
    raise ValueError(f"kind must be 'standard' or 'minmax', got {kind!r}")


def apply_normalisation(x: np.ndarray, norm: dict[str, Any] | None) -> np.ndarray:
    if norm is None:
        return np.asarray(x, dtype=np.float32)
    if norm["kind"] == "standard":
        off, scale = np.asarray(norm["mean"]), np.asarray(norm["std"])
    else:
        off = np.asarray(norm["min"])
        scale = np.asarray(norm["max"]) - off
    return ((np.asarray(x, dtype=np.float64) - off) / scale).astype(np.float32)


@dataclass
class History:
    loss: list[float] = field(default_factory=list)
    val_loss: list[float] = field(default_factory=list)


def fit(module, x: np.ndarray, y: np.ndarray, *, loss: str = "mse", epochs: int = 20, lr: float = 1e-3,
        batch_size: int = 64, weight_decay: float = 0.0, x_val: np.ndarray | None = None, y_val: np.ndarray | None = None,
        seed: int = 0, channels_first: bool = False) -> History:
    """Train ``module`` with Adam on model-side arrays (already normalised, in the module's layout).

    ``loss``: ``mse`` (regression, ``y`` float) or ``cross_entropy`` (classification, ``y`` class indices).
    ``channels_first``: transpose NHWC images to NCHW on the way in. Returns per-epoch losses.
    """
    import torch

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    criterion = torch.nn.MSELoss() if loss == "mse" else torch.nn.CrossEntropyLoss()
    opt = torch.optim.Adam(module.parameters(), lr=lr, weight_decay=weight_decay)

    def tensors(a, b):
        a = np.asarray(a, dtype=np.float32)
        if channels_first:
            a = np.ascontiguousarray(np.transpose(a, (0, 3, 1, 2)))
        tb = torch.from_numpy(np.asarray(b, dtype=np.int64 if loss != "mse" else np.float32))
        return torch.from_numpy(a), tb

    xt, yt = tensors(x, y)
    history = History()
    for _ in range(epochs):
        module.train()
        order = rng.permutation(len(xt))
        total = 0.0
        for start in range(0, len(order), batch_size):
            idx = torch.from_numpy(order[start:start + batch_size])
            opt.zero_grad()
            batch_loss = criterion(module(xt[idx]), yt[idx])
            batch_loss.backward()
            opt.step()
            total += float(batch_loss.detach()) * len(idx)
        history.loss.append(total / len(xt))
        if x_val is not None and y_val is not None:
            module.eval()
            xv, yv = tensors(x_val, y_val)
            with torch.no_grad():
                history.val_loss.append(float(criterion(module(xv), yv)))
    module.eval()
    return history
