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
        return {"kind": "standard", "mean": flat.mean(axis=0).tolist(),
                "std": np.maximum(flat.std(axis=0), eps).tolist()}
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
        batch_size: int = 64, weight_decay: float = 0.0, x_val: np.ndarray | None = None,
        y_val: np.ndarray | None = None,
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

    _check_fit_arguments(loss, keep_best, val_score, x_val, y_val, one_cycle, cosine, class_weights)
    if seed_torch:
        torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    criterion = _criterion(torch, loss, class_weights)
    opt = torch.optim.Adam(module.parameters(), lr=lr, weight_decay=weight_decay)
    xt, yt = _tensors(torch, x, y, loss, channels_first)
    xv = yv = None
    if x_val is not None and y_val is not None:
        xv, yv = _tensors(torch, x_val, y_val, loss, channels_first)
    sched = epoch_sched = None
    if one_cycle:
        steps = epochs * math.ceil(len(xt) / batch_size)
        sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps)
    if cosine:
        epoch_sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, epochs))
    history = History()
    best = _BestEpoch(by_score=val_score is not None)
    t0 = time.perf_counter()
    for epoch in range(epochs):
        module.train()
        order = rng.permutation(len(xt))
        epoch_loss = _train_epoch(torch, module, opt, criterion, xt, yt, order, batch_size, clip_grad_norm, sched)
        history.loss.append(epoch_loss)
        if epoch_sched is not None:
            epoch_sched.step()
        if xv is not None or val_score is not None:
            _validate(torch, module, criterion, xv, yv, val_score, history)
            if keep_best:
                best.offer(epoch, history, module)
        if progress is not None and (epoch % progress_every == progress_every - 1 or epoch == epochs - 1):
            progress(_epoch_line(label, epoch, epochs, history, time.perf_counter() - t0))
    if best.state is not None:
        module.load_state_dict(best.state)
    module.eval()
    history.seconds = time.perf_counter() - t0
    return history


def _check_fit_arguments(loss, keep_best, val_score, x_val, y_val, one_cycle, cosine, class_weights) -> None:
    if keep_best and val_score is None and (x_val is None or y_val is None):
        raise ValueError("keep_best needs validation data (x_val, y_val) or a val_score")
    if one_cycle and cosine:
        raise ValueError("one_cycle and cosine are two learning-rate schedules: choose one")
    if class_weights is not None and loss == "mse":
        raise ValueError("class_weights weigh a cross_entropy loss; loss is 'mse'")


def _criterion(torch, loss: str, class_weights: Sequence[float] | None):
    if loss == "mse":
        return torch.nn.MSELoss()
    weight = None if class_weights is None else torch.tensor(np.asarray(class_weights), dtype=torch.float32)
    return torch.nn.CrossEntropyLoss(weight=weight)


def _tensors(torch, a, b, loss: str, channels_first: bool):
    """(inputs float32, NHWC -> NCHW with ``channels_first``; targets float32, or int64 class ids)."""
    a = np.asarray(a, dtype=np.float32)
    if channels_first:
        a = np.ascontiguousarray(np.transpose(a, (0, 3, 1, 2)))
    tb = torch.from_numpy(np.asarray(b, dtype=np.int64 if loss != "mse" else np.float32))
    return torch.from_numpy(a), tb


def _train_epoch(torch, module, opt, criterion, xt, yt, order: np.ndarray, batch_size: int,
                 clip_grad_norm: float | None, sched) -> float:
    """One pass over the batches in ``order``; the mean training loss per sample."""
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
    return total / len(xt)


def _validate(torch, module, criterion, xv, yv, val_score, history: History) -> None:
    """The validation loss (with validation data) and score (with ``val_score``), in eval mode."""
    module.eval()
    with torch.no_grad():
        if xv is not None:
            history.val_loss.append(float(criterion(module(xv), yv)))
        if val_score is not None:
            history.val_score.append(float(val_score(module)))


class _BestEpoch:
    """The weights of the best epoch so far: highest validation score ``by_score``, else lowest loss."""

    def __init__(self, by_score: bool) -> None:
        self.by_score = by_score
        self.loss, self.score = math.inf, -math.inf
        self.state = None

    def offer(self, epoch: int, history: History, module) -> None:
        if self.by_score:
            if not history.val_score[-1] > self.score:
                return
            self.score = history.val_score[-1]
        else:
            if not history.val_loss[-1] < self.loss:
                return
            self.loss = history.val_loss[-1]
        history.best_epoch = epoch
        self.state = {k: v.detach().clone() for k, v in module.state_dict().items()}


def _epoch_line(label: str, epoch: int, epochs: int, history: History, seconds: float) -> str:
    val = f", validation {history.val_loss[-1]:.6g}" if history.val_loss else ""
    val += f", validation score {history.val_score[-1]:.4g}" if history.val_score else ""
    tag = f"train {label}" if label else "train"
    return f"[{tag}] epoch {epoch + 1}/{epochs}: loss {history.loss[-1]:.6g}{val} ({seconds:.0f} s)"
