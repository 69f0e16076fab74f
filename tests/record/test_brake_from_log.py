"""Record an ev-brake HIL run, train the brake-pressure recipe from the recording, export it, run the bundle."""

from __future__ import annotations

import os

import numpy as np
import pytest

pytest.importorskip("mcap")
pytest.importorskip("torch")

from edge.apps.brake_estimator import DEFAULT_BUNDLE  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    from hil_sim.rigs.ev_brake import run_ev_brake_sim

    directory = tmp_path_factory.mktemp("rec") / "evb"
    live = run_ev_brake_sim(os.path.join(ROOT, DEFAULT_BUNDLE), duration_s=16.0, record=directory)
    return live, str(directory)


def test_the_logged_rows_are_what_the_app_decoded_and_the_device_features(recording):
    from edge.apps.brake_features import WindowFeatures
    from export.from_log import log_signals
    from export.recipes.brake_pressure import FEATURE_NAMES, OUTPUT, SIGNALS, logged_features

    live, directory = recording
    data = log_signals([directory], SIGNALS + (OUTPUT,), rate_hz=100.0)   # 5 s runs, as logged_features cuts them
    at = np.searchsorted(np.round(live.t_s, 6), np.round(data["t_s"], 6))
    assert np.array_equal(np.round(live.t_s[at], 6), np.round(data["t_s"], 6)) and len(at) > 1200
    np.testing.assert_array_equal(np.stack([data[s] for s in SIGNALS], axis=1).astype(np.float32),
                                  live.signals[at].astype(np.float32))    # the app's own decode (float32 in the app)
    assert np.abs(data[OUTPUT] - live.truth[at]).max() <= 0.5e-4 + 1e-9     # the DBC's 1e-4 MPa step
    rows = logged_features([directory], 100.0)
    assert rows["x"].shape[1] == len(FEATURE_NAMES) and len(np.unique(rows["run"])) >= 3
    first = rows["run"] == rows["run"][0]
    wire = np.stack([data[s] for s in SIGNALS], axis=1)[data["run"] == rows["run"][0]]
    x, ready = WindowFeatures.from_names(FEATURE_NAMES, batch=1).compute(wire[None])
    np.testing.assert_array_equal(rows["x"][first], x[0][ready[0]])


@pytest.mark.slow
def test_the_brake_recipe_trains_and_exports_from_a_recording_alone(recording, tmp_path):
    from edge.runtime import load
    from export.recipes import brake_pressure

    _, directory = recording
    cfg = brake_pressure.RecipeConfig.tiny()
    cfg.from_log, cfg.simulate, cfg.val_runs = (directory,), False, 1
    out = tmp_path / "from_log.edgebundle"
    result = brake_pressure.build(cfg, out)
    info = result.manifest["training"]["dataset"]
    assert "recorded CAN logs" in info["source"] and "run_ev_cycles" not in info["source"]
    assert info["recorded_samples"] > 1000
    with load(out, backend="tflite") as model:
        y = model(np.zeros((1, len(brake_pressure.FEATURE_NAMES)), dtype=np.float32) + 1.0)
        assert y.shape == (1, 1) and np.isfinite(y).all()
