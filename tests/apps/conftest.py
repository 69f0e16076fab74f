"""Fixtures the app tests share: a short ``edge_sim`` CAN root, the module's shipped bundle loaded
through INT8 TFLite, a model wrapper that records what reaches the model, a CAN source that injects
NaN into one decoded feature, the check that an app module imports only numpy and the standard
library, and ``edge run APP --sim`` run through the command line (more scaffolds: ``_can_app.py``)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from typing import Any, Callable

import numpy as np
import pytest

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
#: What an ``edge.apps`` module must not import at module level (device core: numpy + stdlib).
HEAVY_MODULES = ("can", "cantools", "torch", "tensorflow", "onnxruntime", "hil_sim", "export")


@pytest.fixture(scope="module")
def model(request):
    """The test module's ``BUNDLE`` loaded with the INT8 TFLite backend (one thread)."""
    pytest.importorskip("ai_edge_litert")
    import edge.runtime

    loaded = edge.runtime.load(request.module.BUNDLE, backend="tflite", num_threads=1)
    yield loaded
    loaded.close()


class RecordingModel:
    """A model, recording every input it is called with (to prove what reaches it)."""

    def __init__(self, inner):
        self.inner = inner
        self.inputs, self.outputs = inner.inputs, inner.outputs
        self.manifest, self.selection = inner.manifest, inner.selection
        self.calls: list[np.ndarray] = []

    def __call__(self, x):
        self.calls.append(np.array(x, dtype=np.float64))
        return self.inner(x)


class NaNInjectingSource:
    """A real CanSource whose decoded ``feature`` reads NaN while ``inject`` is set (a CAN frame cannot
    carry NaN for an integer-scaled signal, but a decoder or a driver upstream can)."""

    def __init__(self, inner, feature: str):
        self.inner = inner
        self._index = list(inner.feature_names).index(feature)
        self.inject = False

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def features(self, out=None):
        out, stale = self.inner.features(out)
        if self.inject:
            out[self._index] = np.nan
        return out, stale


@pytest.fixture
def nan_source() -> type[NaNInjectingSource]:
    """``nan_source(can_source, feature)`` wraps a CanSource in a :class:`NaNInjectingSource`."""
    return NaNInjectingSource


@pytest.fixture
def recording() -> type[RecordingModel]:
    """``recording(model)`` wraps a model in a :class:`RecordingModel`."""
    return RecordingModel


@pytest.fixture
def heavy_imports() -> Callable[..., list[str]]:
    """``heavy_imports("edge.apps.x", ...)``: the :data:`HEAVY_MODULES` that importing those modules
    in a fresh interpreter loads (the app modules must load none)."""

    def check(*modules: str) -> list[str]:
        code = (f"import sys, {', '.join(modules)}\n"
                f"print(','.join(m for m in {HEAVY_MODULES!r} if m in sys.modules))")
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                             env={**os.environ, "PYTHONPATH": REPO}, check=True)
        return [m for m in out.stdout.strip().split(",") if m]

    return check


@pytest.fixture
def sim_command(tmp_path, can_root, monkeypatch, capsys) -> Callable[..., dict[str, Any]]:
    """``sim_command("van", BUNDLE, "--duration", "2")``: ``edge run van BUNDLE --sim --duration 2
    --plot PNG --json`` through the command line on the fresh :func:`can_root`; asserts it exits 0
    and writes the plot (over 10 kB), and returns the printed JSON summary."""
    pytest.importorskip("matplotlib")
    from edge.cli import main

    monkeypatch.setenv("EDGE_SIM_CAN_DIR", can_root)

    def run(app: str, bundle: str, *options: str) -> dict[str, Any]:
        png = tmp_path / f"{app}.png"
        assert main(["run", app, bundle, "--sim", *options, "--plot", str(png), "--json"]) == 0
        summary = json.loads(capsys.readouterr().out)
        assert png.stat().st_size > 10_000
        return summary

    return run
