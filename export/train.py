"""A small generic training helper for the project's models (full-batch-friendly, CPU, seeded).

Example::

    norm = fit_normalisation(x_train)                     # {"kind": "standard", "mean": [...], "std": [...]}
    model = roll_sideslip_mlp()
    history = fit(model, normalise(x_train, norm), y_train_norm, loss="mse", epochs=50)
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable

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
    """Per-epoch mean training loss and validation loss; ``best_epoch`` (0-based) is the epoch whose
    weights the module holds when ``keep_best``; ``seconds`` the training time."""

    loss: list[float] = field(default_factory=list)
    val_loss: list[float] = field(default_factory=list)
    best_epoch: int = -1
    seconds: float = 0.0


def fit(module, x: np.ndarray, y: np.ndarray, *, loss: str = "mse", epochs: int = 20, lr: float = 1e-3,
        batch_size: int = 64, weight_decay: float = 0.0, x_val: np.ndarray | None = None, y_val: np.ndarray | None = None,
        seed: int = 0, seed_torch: bool = True, channels_first: bool = False, one_cycle: bool = False,
        keep_best: bool = False, progress: Callable[[str], None] | None = None, progress_every: int = 10) -> History:
    """Train ``module`` with Adam on model-side arrays (already normalised, in the module's layout).

    ``loss``: ``mse`` (regression, ``y`` float) or ``cross_entropy`` (classification, ``y`` class indices).
    ``seed`` seeds the batch order (numpy) and, with ``seed_torch``, torch (dropout, and the module's
    initialisation if it is created afterwards; a recipe that seeded torch before building the module
    passes ``seed_torch=False`` to keep that stream). ``channels_first``: transpose NHWC images to NCHW
    on the way in. ``one_cycle``: a one-cycle learning-rate schedule peaking at ``lr``. ``keep_best``:
    end with the weights of the epoch with the lowest validation loss (needs ``x_val``/``y_val``).
    ``progress`` gets a line every ``progress_every`` epochs and after the last. Returns the history.
    """
    import torch

    if keep_best and (x_val is None or y_val is None):
        raise ValueError("keep_best needs validation data (x_val, y_val)")
    if seed_torch:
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
    xv = yv = None
    if x_val is not None and y_val is not None:
        xv, yv = tensors(x_val, y_val)
    sched = None
    if one_cycle:
        sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=epochs * math.ceil(len(xt) / batch_size))
    history = History()
    best_loss, best_state = math.inf, None
    t0 = time.perf_counter()
    for epoch in range(epochs):
        module.train()
        order = rng.permutation(len(xt))
        total = 0.0
        for start in range(0, len(order), batch_size):
            idx = torch.from_numpy(order[start:start + batch_size])
            opt.zero_grad()
            batch_loss = criterion(module(xt[idx]), yt[idx])
            batch_loss.backward()
            opt.step()
            if sched is not None:
                sched.step()
            total += float(batch_loss.detach()) * len(idx)
        history.loss.append(total / len(xt))
        if xv is not None:
            module.eval()
            with torch.no_grad():
                history.val_loss.append(float(criterion(module(xv), yv)))
            if keep_best and history.val_loss[-1] < best_loss:
                best_loss, history.best_epoch = history.val_loss[-1], epoch
                best_state = {k: v.detach().clone() for k, v in module.state_dict().items()}
        if progress is not None and (epoch % progress_every == progress_every - 1 or epoch == epochs - 1):
            val = f", validation {history.val_loss[-1]:.6g}" if history.val_loss else ""
            progress(f"[train] epoch {epoch + 1}/{epochs}: loss {history.loss[-1]:.6g}{val} ({time.perf_counter() - t0:.0f} s)")
    if best_state is not None:
        module.load_state_dict(best_state)
    module.eval()
    history.seconds = time.perf_counter() - t0
    return history
