"""Record a HIL run, train a recipe from the recording alone, export it, run the bundle: the van (roll +
sideslip), the EV brake (brake pressure), the traction detector (classes), the hybrid (a residual on its
physics observer) and the hybrid tyre load, each through the shared export.from_log."""

from __future__ import annotations

import importlib
import os

import numpy as np
import pytest

pytest.importorskip("mcap")
pytest.importorskip("torch")

from edge.apps import (  # noqa: E402
    brake_estimator,
    hybrid_estimator,
    traction_detector,
    tyre_load_estimator,
    van_estimator,
)

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


#: The recordings the tests train on: name -> (the rig's run, its app's default bundle, simulated seconds
#: (None: the scenario's own), the run's own options).
RECORDINGS = {
    "van": ("hil_sim.rigs.van:run_van_sim", van_estimator.DEFAULT_BUNDLE, 12.0, {}),
    "evb": ("hil_sim.rigs.ev_brake:run_ev_brake_sim", brake_estimator.DEFAULT_BUNDLE, 16.0, {}),
    "fs-lockup": ("hil_sim.rigs.traction:run_traction_sim", traction_detector.DEFAULT_BUNDLE, None,
                  {"scenario": "lockup"}),
    "fs-powerover": ("hil_sim.rigs.traction:run_traction_sim", traction_detector.DEFAULT_BUNDLE, None,
                     {"scenario": "powerover"}),
    "vehicle": ("hil_sim.rigs.hybrid:run_hybrid_sim", hybrid_estimator.DEFAULT_BUNDLE, 8.0, {}),
    "tyre_load": ("hil_sim.rigs.tyre_load:run_tyre_load_sim", tyre_load_estimator.DEFAULT_BUNDLE, 10.0, {}),
}
TRACTION = ("fs-lockup", "fs-powerover")


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """``recorded(name)``: (the live run's result, its recording's directory) of the lockstep HIL run
    :data:`RECORDINGS` names, recorded as it ran, once per module."""
    done: dict[str, tuple] = {}

    def get(name: str) -> tuple:
        if name not in done:
            target, bundle, duration_s, options = RECORDINGS[name]
            module, function = target.split(":")
            run_sim = getattr(importlib.import_module(module), function)
            directory = tmp_path_factory.mktemp("rec") / name
            live = run_sim(os.path.join(ROOT, bundle), duration_s=duration_s, record=directory, **options)
            done[name] = (live, str(directory))
        return done[name]

    return get


def _rows_at_live_cycles(live, data) -> np.ndarray:
    """The live run's cycle of each logged row (the logged times are a subset of the live cycles')."""
    at = np.searchsorted(np.round(live.t_s, 6), np.round(data["t_s"], 6))
    assert np.array_equal(np.round(live.t_s[at], 6), np.round(data["t_s"], 6))
    return at


def _trained_from_log_alone(recipe, cfg, directory: str, out, n_inputs: int | tuple, n_outputs: int) -> dict:
    """Build ``recipe`` on the recording alone, run the bundle once; returns the manifest's dataset record.
    ``n_inputs``: the features of one input row, or the input's whole shape."""
    from edge.runtime import load

    cfg.from_log, cfg.simulate = (directory,), False
    info = recipe.build(cfg, out).manifest["training"]["dataset"]
    assert "recorded CAN logs" in info["source"]
    with load(out, backend="tflite") as model:
        shape = n_inputs if isinstance(n_inputs, tuple) else (1, n_inputs)
        y = model(np.zeros(shape, dtype=np.float32) + 1.0)
        assert y.shape == (1, n_outputs) and np.isfinite(y).all()
    return info


def test_log_signals_are_what_the_van_app_decoded(recorded):
    from export.from_log import log_signals
    from export.recipes.roll_sideslip import FEATURES, OUTPUTS

    live, directory = recorded("van")
    data = log_signals([directory], FEATURES + OUTPUTS, rate_hz=50.0, segment_s=4.0)
    assert len(np.unique(data["run"])) >= 3    # 12 s cut into 4 s runs
    at = _rows_at_live_cycles(live, data)
    features = np.stack([data[f] for f in FEATURES], axis=1)
    np.testing.assert_array_equal(features.astype(np.float32), live.features[at])   # the device's own decode
    assert np.abs(np.stack([data[o] for o in OUTPUTS], axis=1) - live.truth[at]).max() <= 0.5e-4 + 1e-9


def test_the_logged_rows_are_what_the_brake_app_decoded_and_the_device_features(recorded):
    from edge.apps.brake_features import WindowFeatures
    from export.from_log import log_signals
    from export.recipes.brake_pressure import FEATURE_NAMES, OUTPUT, SIGNALS, logged_features

    live, directory = recorded("evb")
    data = log_signals([directory], SIGNALS + (OUTPUT,), rate_hz=100.0)   # 5 s runs, as logged_features cuts them
    at = _rows_at_live_cycles(live, data)
    assert len(at) > 1200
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
def test_the_van_recipe_trains_and_exports_from_a_recording_alone(recorded, tmp_path):
    from export.recipes import roll_sideslip

    cfg = roll_sideslip.RecipeConfig.tiny()
    cfg.epochs = 3
    info = _trained_from_log_alone(roll_sideslip, cfg, recorded("van")[1], tmp_path / "from_log.edgebundle",
                                   len(roll_sideslip.feature_names(cfg)), 2)
    assert "hil_sim.scenarios" not in info["source"]
    assert set(info["samples_by_manoeuvre"]) == {"recorded"} and info["samples"] > 300


@pytest.mark.slow
def test_the_brake_recipe_trains_and_exports_from_a_recording_alone(recorded, tmp_path):
    from export.recipes import brake_pressure

    cfg = brake_pressure.RecipeConfig.tiny()
    cfg.val_runs = 1
    info = _trained_from_log_alone(brake_pressure, cfg, recorded("evb")[1], tmp_path / "from_log.edgebundle",
                                   len(brake_pressure.FEATURE_NAMES), 1)
    assert "run_ev_cycles" not in info["source"] and info["recorded_samples"] > 1000


def test_the_logged_traction_runs_are_the_apps_raw_channels_the_devices_features_and_the_rigs_labels(
        recorded):
    from edge.apps.traction_features import features_of_run
    from export.recipes.traction_loss import logged_runs

    labels = []
    for live, directory in map(recorded, TRACTION):
        runs = logged_runs([directory])
        assert {r.scenario for r in runs} == {"recorded"} and len(runs) >= 1
        for run in runs:
            at = _rows_at_live_cycles(live, {"t_s": run.t_s})
            np.testing.assert_array_equal(run.raw, live.raw[at])          # the app's own decode
            np.testing.assert_array_equal(run.labels, live.truth[at])     # FS_REFERENCE: the rig's truth label
        stretch = _rows_at_live_cycles(live, {"t_s": np.concatenate([r.t_s for r in runs])})
        np.testing.assert_array_equal(np.concatenate([r.features for r in runs]),   # one gap-free stretch: the
                                      features_of_run(live.raw[stretch]))          # device's features over it
        labels += [r.labels for r in runs]
    runs = logged_runs([recorded(n)[1] for n in TRACTION])
    assert len(runs) == sum(len(logged_runs([recorded(n)[1]])) for n in TRACTION)
    labels = np.concatenate(labels)
    assert set(np.unique(labels)) == {0, 2, 3}                            # GRIP, LOCKUP, POWEROVER


@pytest.mark.parametrize("task", ["vehicle", "tyre_load"])
def test_the_logged_hybrid_rows_carry_the_apps_own_physics_and_the_reference_truth(task, recorded):
    from export.recipes.hybrid_estimator import logged_table, task_layout

    live, directory = recorded(task)
    data = logged_table([directory], task)
    at = _rows_at_live_cycles(live, data)
    assert len(np.unique(data["run"])) >= 2 and len(at) > 700
    physics = [c for c in task_layout(task)["features"] if c.endswith(("_pm_rad", "_pm_rads", "_pm_n"))]
    # the physical models stepped over the decoded float32 sensors exactly as the app stepped them
    np.testing.assert_array_equal(np.stack([data[c] for c in physics], axis=1), live.physics[at].reshape(len(at), -1))
    truth = live.truth[at].reshape(len(at), -1)
    if task == "vehicle":
        pm = np.stack([data["sideslip_pm_rad"], data["yaw_rate_pm_rads"]], axis=1)
        residual = np.stack([data["residual_sideslip_rad"], data["residual_yaw_rate_rads"]], axis=1)
        assert np.abs(pm + residual - truth).max() <= 0.5e-4 + 1e-9        # the DBC's 1e-4 rad step
    else:
        assert np.abs(data["true_tyre_load_n"] - truth[:, 0]).max() <= 0.25 + 1e-9   # the DBC's 0.5 N step


@pytest.mark.slow
def test_the_traction_recipe_trains_and_exports_three_bundles_from_recordings_alone(recorded, tmp_path):
    from edge.runtime import load
    from export.recipes import traction_loss

    cfg = traction_loss.RecipeConfig.tiny()
    cfg.from_log, cfg.simulate = tuple(recorded(n)[1] for n in TRACTION), False
    cfg.log_segment_s, cfg.val_fraction = 1.5, 0.25   # 13 s of driving: validation pieces between training ones
    # an 8-unit GRU trained for 2 epochs on 13 s: its INT8 agreement is no claim here (the shipped gates are the
    # config's defaults); the pipeline is: record -> train -> export -> load -> run
    cfg.int8_min_agreement, cfg.max_f1_drop = 0.0, 1.0
    result = traction_loss.build(cfg, tmp_path)
    info = result.manifests["single"]["training"]["dataset"]
    assert "recorded CAN logs" in info["source"] and "hil_sim.scenarios.traction (" not in info["source"]
    assert info["vehicles"] == ["recorded"] and info["recorded_runs"] >= 2
    with load(result.bundles["single"], backend="tflite") as model:
        logits = model(np.ones((1, 20, 29), dtype=np.float32))
        assert logits.shape == (1, 6) and np.isfinite(logits).all()


@pytest.mark.slow
@pytest.mark.parametrize("task", ["vehicle", "tyre_load"])
def test_the_hybrid_recipe_trains_and_exports_from_a_recording_alone(task, recorded, tmp_path):
    from export.recipes import hybrid_estimator

    cfg = hybrid_estimator.RecipeConfig.tiny(task)
    cfg.cross_vehicles, cfg.cross_manoeuvres, cfg.in_family_test_vehicles = (), (), 0   # the held-out runs suffice
    layout = hybrid_estimator.task_layout(task)
    info = _trained_from_log_alone(hybrid_estimator, cfg, recorded(task)[1],
                                   tmp_path / "from_log.edgebundle", (1, cfg.window, len(layout["features"])),
                                   len(layout["outputs"]))
    assert "seed 003" not in info["source"] and info["recorded_samples"] == info["samples"] > 700
