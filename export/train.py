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
from typing import Any, Callable, Sequence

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


def invert_normalisation(y: np.ndarray, norm: dict[str, Any] | None) -> np.ndarray:
    """Normalised values back to physical units (float64): the inverse of :func:`apply_normalisation`."""
    y = np.asarray(y, dtype=np.float64)
    if norm is None:
        return y
    if norm["kind"] == "standard":
        return y * np.asarray(norm["std"]) + np.asarray(norm["mean"])
    lo = np.asarray(norm["min"])
    return y * (np.asarray(norm["max"]) - lo) + lo


@dataclass
class Trained:
    """A trained regression module with the normalisations of its inputs (``norm_x``) and targets
    (``norm_y``) in the manifest's form, the recipe's per-epoch ``history``, the epoch whose weights
    it holds (``best_epoch``, 0-based) and the training time in seconds."""

    module: Any
    norm_x: dict[str, Any]
    norm_y: dict[str, Any]
    history: dict[str, list[float]]
    best_epoch: int
    seconds: float

    def predict(self, x: np.ndarray) -> np.ndarray:
        """The module on physical-unit inputs, its outputs in physical units (float64)."""
        import torch

        with torch.no_grad():
            y = self.module(torch.from_numpy(apply_normalisation(x, self.norm_x))).numpy()
        return invert_normalisation(y, self.norm_y)


@dataclass
class History:
    """Per-epoch mean training loss, validation loss and validation score (with ``val_score``);
    ``best_epoch`` (0-based) is the epoch whose weights the module holds when ``keep_best``;
    ``seconds`` the training time."""

    loss: list[float] = field(default_factory=list)
    val_loss: list[float] = field(default_factory=list)
    val_score: list[float] = field(default_factory=list)
    best_epoch: int = -1
    seconds: float = 0.0


def fit(module, x: np.ndarray, y: np.ndarray, *, loss: str = "mse", epochs: int = 20, lr: float = 1e-3,
        batch_size: int = 64, weight_decay: float = 0.0, x_val: np.ndarray | None = None, y_val: np.ndarray | None = None,
        seed: int = 0, seed_torch: bool = True, channels_first: bool = False, one_cycle: bool = False,
        keep_best: bool = False, progress: Callable[[str], None] | None = None, progress_every: int = 10,
        cosine: bool = False, class_weights: Sequence[float] | None = None, clip_grad_norm: float | None = None,
        val_score: Callable[[Any], float] | None = None, label: str = "") -> History:
    """Train ``module`` with Adam on model-side arrays (already normalised, in the module's layout).

    ``loss``: ``mse`` (regression, ``y`` float) or ``cross_entropy`` (classification, ``y`` class indices).
    ``seed`` seeds the batch order (numpy) and, with ``seed_torch``, torch (dropout, and the module's
    initialisation if it is created afterwards; a recipe that seeded torch before building the module
    passes ``seed_torch=False`` to keep that stream). ``channels_first``: transpose NHWC images to NCHW
    on the way in. ``one_cycle``: a one-cycle learning-rate schedule peaking at ``lr`` (stepped per
    batch); ``cosine``: cosine annealing from ``lr`` over the epochs (stepped per epoch).
    ``class_weights``: per-class weights of the cross-entropy. ``clip_grad_norm``: clip the gradients'
    total norm to this before each step. ``val_score(module)``: a validation figure, higher is
    better, computed after each epoch in eval mode without gradients. ``keep_best``: end with the
    weights of the epoch with the highest ``val_score`` if given, else the lowest validation loss
    (needs ``x_val``/``y_val``). ``progress`` gets a line (tagged ``[train LABEL]``) every
    ``progress_every`` epochs and after the last. Returns the history.
    """
    import torch

    if keep_best and val_score is None and (x_val is None or y_val is None):
        raise ValueError("keep_best needs validation data (x_val, y_val) or a val_score")
    if one_cycle and cosine:
        raise ValueError("one_cycle and cosine are two learning-rate schedules: choose one")
    if class_weights is not None and loss == "mse":
        raise ValueError("class_weights weigh a cross_entropy loss; loss is 'mse'")
    if seed_torch:
        torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    if loss == "mse":
        criterion = torch.nn.MSELoss()
    else:
        weight = None if class_weights is None else torch.tensor(np.asarray(class_weights), dtype=torch.float32)
        criterion = torch.nn.CrossEntropyLoss(weight=weight)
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
    sched = epoch_sched = None
    if one_cycle:
        sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=epochs * math.ceil(len(xt) / batch_size))
    if cosine:
        epoch_sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, epochs))
    history = History()
    best_loss, best_score, best_state = math.inf, -math.inf, None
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
            if clip_grad_norm is not None:
                torch.nn.utils.clip_grad_norm_(module.parameters(), clip_grad_norm)
            opt.step()
            if sched is not None:
                sched.step()
            total += float(batch_loss.detach()) * len(idx)
        if epoch_sched is not None:
            epoch_sched.step()
        history.loss.append(total / len(xt))
        if xv is not None or val_score is not None:
            module.eval()
            with torch.no_grad():
                if xv is not None:
                    history.val_loss.append(float(criterion(module(xv), yv)))
                if val_score is not None:
                    history.val_score.append(float(val_score(module)))
            if keep_best and (history.val_score[-1] > best_score if val_score is not None
                              else history.val_loss[-1] < best_loss):
                if val_score is not None:
                    best_score = history.val_score[-1]
                else:
                    best_loss = history.val_loss[-1]
                history.best_epoch = epoch
                best_state = {k: v.detach().clone() for k, v in module.state_dict().items()}
        if progress is not None and (epoch % progress_every == progress_every - 1 or epoch == epochs - 1):
            val = f", validation {history.val_loss[-1]:.6g}" if history.val_loss else ""
            val += f", validation score {history.val_score[-1]:.4g}" if history.val_score else ""
            tag = f"train {label}" if label else "train"
            progress(f"[{tag}] epoch {epoch + 1}/{epochs}: loss {history.loss[-1]:.6g}{val} ({time.perf_counter() - t0:.0f} s)")
    if best_state is not None:
        module.load_state_dict(best_state)
    module.eval()
    history.seconds = time.perf_counter() - t0
    return history
