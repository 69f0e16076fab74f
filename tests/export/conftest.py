"""Fixtures for the export tests: small synthetic tasks, briefly trained models, and their bundles
(each exported once per test session, since a conversion takes seconds)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from export.train import apply_normalisation, fit, fit_normalisation  # noqa: E402


@dataclass
class Task:
    module: object
    spec: dict
    x: np.ndarray  # physical units, user layout
    labels: np.ndarray | None = None


def mlp_task(n: int = 320, seed: int = 0) -> Task:
    """Van-like regression: 6 features (physical units with offsets) -> roll, sideslip (rad)."""
    from export.models.mlp import tiny_mlp

    rng = np.random.default_rng(seed)
    x = rng.normal([0, 0, 0, 0, 0, 15], [2, 2, 0.2, 0.3, 0.1, 5], size=(n, 6)).astype(np.float32)
    y = np.stack([0.05 * x[:, 1] + 0.1 * x[:, 2], 0.02 * x[:, 3] * x[:, 5] / 15 - 0.1 * x[:, 4]], 1).astype(np.float32)
    nx, ny = fit_normalisation(x), fit_normalisation(y)
    torch.manual_seed(seed)
    model = tiny_mlp(in_features=6, out_features=2, hidden=16)
    fit(model, apply_normalisation(x, nx), apply_normalisation(y, ny), epochs=25, lr=3e-3, seed=seed)
    spec = {
        "model": {"name": "tiny_mlp", "version": "0.1.0", "task": "regression"},
        "rate_hz": 50,
        "inputs": [{"name": "features", "shape": [1, 6], "layout": "NC",
                    "feature_names": ["ax_mps2", "ay_mps2", "roll_rate_radps", "yaw_rate_radps", "steer_rad", "vx_mps"],
                    "normalisation": nx}],
        "outputs": [{"name": "state", "shape": [1, 2], "feature_names": ["roll_rad", "sideslip_rad"],
                     "units": ["rad", "rad"], "normalisation": ny}],
    }
    return Task(model, spec, x)


def gru_task(n: int = 240, window: int = 8, features: int = 6, seed: int = 0) -> Task:
    """Traction-loss-like classification over a fixed window (batch, time, features)."""
    from export.models.recurrent import traction_gru

    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, window, features)).astype(np.float32) * [1, 2, 1, 0.5, 1, 3] + [0, 5, 0, 0, 1, 0]
    x = x.astype(np.float32)
    labels = ((x[:, -3:, 0].mean(1) + 0.3 * (x[:, -2:, 1].mean(1) - 5)) > 0.2).astype(np.int64)
    nx = fit_normalisation(x)
    torch.manual_seed(seed)
    model = traction_gru(n_features=features, window=window, hidden=8, n_classes=2)
    fit(model, apply_normalisation(x, nx), labels, loss="cross_entropy", epochs=20, lr=1e-2, seed=seed)
    spec = {
        "model": {"name": "tiny_gru", "version": "0.1.0", "task": "classification"},
        "rate_hz": 20,
        "inputs": [{"name": "sequence", "shape": [1, window, features], "layout": "NTC", "normalisation": nx}],
        "outputs": [{"name": "logits", "shape": [1, 2], "class_labels": ["grip", "traction_loss"]}],
    }
    return Task(model, spec, x, labels)


def cnn_task(n: int = 160, size: int = 32, seed: int = 0, epochs: int = 20) -> Task:
    """Camera-like regression: NHWC frames (0..255) of a tilted bar -> its angle (rad)."""
    from export.models.cnn import tilted_bar_frames, tiny_cnn

    frames, angle = tilted_bar_frames(np.random.default_rng(seed), n, size, bar_width=0.08)
    nx, ny = fit_normalisation(frames), fit_normalisation(angle[:, None])
    torch.manual_seed(seed)
    model = tiny_cnn()
    fit(model, apply_normalisation(frames, nx), apply_normalisation(angle[:, None], ny), epochs=epochs, lr=3e-3,
        seed=seed, channels_first=True)
    spec = {
        "model": {"name": "tiny_cnn", "version": "0.1.0", "task": "regression"},
        "rate_hz": 100,
        "inputs": [{"name": "image", "shape": [1, size, size, 3], "layout": "NHWC", "normalisation": nx}],
        "outputs": [{"name": "angle", "shape": [1, 1], "feature_names": ["lean_angle_rad"], "units": ["rad"],
                     "normalisation": ny}],
    }
    return Task(model, spec, frames)


def torch_reference(task: Task, x: np.ndarray) -> np.ndarray:
    """The trained module in physical units, computed here independently of the export code."""
    inp = task.spec["inputs"][0]
    xn = apply_normalisation(x, inp["normalisation"])
    if inp.get("layout") == "NHWC":
        xn = np.transpose(xn, (0, 3, 1, 2))
    with torch.no_grad():
        y = task.module(torch.from_numpy(np.ascontiguousarray(xn))).numpy()
    out_norm = task.spec["outputs"][0].get("normalisation")
    if out_norm is None:
        return y
    return y * np.asarray(out_norm["std"]) + np.asarray(out_norm["mean"])


@pytest.fixture(scope="session")
def mlp(tmp_path_factory) -> Task:
    return mlp_task()


@pytest.fixture(scope="session")
def gru(tmp_path_factory) -> Task:
    return gru_task()


@pytest.fixture(scope="session")
def cnn(tmp_path_factory) -> Task:
    return cnn_task()


def export_task(task: Task, out: Path, **kwargs):
    from export import export_bundle

    data = {task.spec["inputs"][0]["name"]: task.x}
    if task.labels is not None:
        data["labels"] = task.labels
    return export_bundle(task.module, task.spec, data, out, **kwargs)


@pytest.fixture(scope="session")
def gru_bundle(gru, tmp_path_factory):
    return export_task(gru, tmp_path_factory.mktemp("gru") / "gru.edgebundle")


@pytest.fixture(scope="session")
def cnn_bundle(cnn, tmp_path_factory):
    return export_task(cnn, tmp_path_factory.mktemp("cnn") / "cnn.edgebundle")
