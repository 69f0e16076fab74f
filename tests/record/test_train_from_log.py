"""Record a HIL run, train the van recipe from the recording alone, export it, run the bundle."""

from __future__ import annotations

import os

import numpy as np
import pytest

pytest.importorskip("mcap")
pytest.importorskip("torch")

from edge.apps.van_estimator import DEFAULT_BUNDLE  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    from hil_sim.rigs.van import run_van_sim

    directory = tmp_path_factory.mktemp("rec") / "van"
    live = run_van_sim(os.path.join(ROOT, DEFAULT_BUNDLE), duration_s=12.0, record=directory)
    return live, str(directory)


def test_log_signals_are_what_the_app_decoded(recording):
    from export.from_log import log_signals
    from export.recipes.roll_sideslip import FEATURES, OUTPUTS

    live, directory = recording
    data = log_signals([directory], FEATURES + OUTPUTS, rate_hz=50.0, segment_s=4.0)
    assert len(np.unique(data["run"])) >= 3    # 12 s cut into 4 s runs
    at = np.searchsorted(np.round(live.t_s, 6), np.round(data["t_s"], 6))
    features = np.stack([data[f] for f in FEATURES], axis=1)
    np.testing.assert_array_equal(features.astype(np.float32), live.features[at])   # the device's own decode
    assert np.abs(np.stack([data[o] for o in OUTPUTS], axis=1) - live.truth[at]).max() <= 0.5e-4 + 1e-9


@pytest.mark.slow
def test_the_van_recipe_trains_and_exports_from_a_recording_alone(recording, tmp_path):
    from edge.runtime import load
    from export.recipes import roll_sideslip

    _, directory = recording
    cfg = roll_sideslip.RecipeConfig.tiny()
    cfg.from_log, cfg.simulate, cfg.epochs = (directory,), False, 3
    out = tmp_path / "from_log.edgebundle"
    result = roll_sideslip.build(cfg, out)
    info = result.manifest["training"]["dataset"]
    assert "recorded CAN logs" in info["source"] and "hil_sim.scenarios" not in info["source"]
    assert set(info["samples_by_manoeuvre"]) == {"recorded"} and info["samples"] > 300
    with load(out, backend="tflite") as model:
        y = model(np.zeros((1, len(roll_sideslip.feature_names(cfg))), dtype=np.float32) + 1.0)
        assert y.shape == (1, 2) and np.isfinite(y).all()
