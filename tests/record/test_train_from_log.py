"""Record a HIL run, train a recipe from the recording alone, export it, run the bundle: the van (roll +
sideslip), the EV brake (brake pressure), the traction detector (classes), the hybrid (a residual on its
physics observer) and the hybrid tyre load, each through the shared export.from_log."""

from __future__ import annotations

import os

import numpy as np
import pytest

pytest.importorskip("mcap")
pytest.importorskip("torch")

from edge.apps import brake_estimator, hybrid_estimator, traction_detector, tyre_load_estimator, van_estimator  # noqa: E402,I001

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _record(tmp_path_factory, run_sim, default_bundle: str, name: str, duration_s: float):
    """(the live run's result, its recording's directory) of one lockstep HIL run recorded as it ran."""
    directory = tmp_path_factory.mktemp("rec") / name
    live = run_sim(os.path.join(ROOT, default_bundle), duration_s=duration_s, record=directory)
    return live, str(directory)


@pytest.fixture(scope="module")
def van_recording(tmp_path_factory):
    from hil_sim.rigs.van import run_van_sim

    return _record(tmp_path_factory, run_van_sim, van_estimator.DEFAULT_BUNDLE, "van", 12.0)


@pytest.fixture(scope="module")
def brake_recording(tmp_path_factory):
    from hil_sim.rigs.ev_brake import run_ev_brake_sim

    return _record(tmp_path_factory, run_ev_brake_sim, brake_estimator.DEFAULT_BUNDLE, "evb", 16.0)


@pytest.fixture(scope="module")
def traction_recordings(tmp_path_factory):
    """Two events (a lock-up and a power oversteer), each a recorded lockstep run of the traction rig."""
    from hil_sim.rigs.traction import run_traction_sim

    return [_record(tmp_path_factory, lambda b, s=scenario, **kw: run_traction_sim(b, s, **kw),
                    traction_detector.DEFAULT_BUNDLE, f"fs-{scenario}", None) for scenario in ("lockup", "powerover")]


@pytest.fixture(scope="module")
def hybrid_recording(tmp_path_factory):
    from hil_sim.rigs.hybrid import run_hybrid_sim

    return _record(tmp_path_factory, run_hybrid_sim, hybrid_estimator.DEFAULT_BUNDLE, "hybrid", 8.0)


@pytest.fixture(scope="module")
def tyre_recording(tmp_path_factory):
    from hil_sim.rigs.tyre_load import run_tyre_load_sim

    return _record(tmp_path_factory, run_tyre_load_sim, tyre_load_estimator.DEFAULT_BUNDLE, "tyre", 10.0)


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


def test_log_signals_are_what_the_van_app_decoded(van_recording):
    from export.from_log import log_signals
    from export.recipes.roll_sideslip import FEATURES, OUTPUTS

    live, directory = van_recording
    data = log_signals([directory], FEATURES + OUTPUTS, rate_hz=50.0, segment_s=4.0)
    assert len(np.unique(data["run"])) >= 3    # 12 s cut into 4 s runs
    at = _rows_at_live_cycles(live, data)
    features = np.stack([data[f] for f in FEATURES], axis=1)
    np.testing.assert_array_equal(features.astype(np.float32), live.features[at])   # the device's own decode
    assert np.abs(np.stack([data[o] for o in OUTPUTS], axis=1) - live.truth[at]).max() <= 0.5e-4 + 1e-9


def test_the_logged_rows_are_what_the_brake_app_decoded_and_the_device_features(brake_recording):
    from edge.apps.brake_features import WindowFeatures
    from export.from_log import log_signals
    from export.recipes.brake_pressure import FEATURE_NAMES, OUTPUT, SIGNALS, logged_features

    live, directory = brake_recording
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
def test_the_van_recipe_trains_and_exports_from_a_recording_alone(van_recording, tmp_path):
    from export.recipes import roll_sideslip

    cfg = roll_sideslip.RecipeConfig.tiny()
    cfg.epochs = 3
    info = _trained_from_log_alone(roll_sideslip, cfg, van_recording[1], tmp_path / "from_log.edgebundle",
                                   len(roll_sideslip.feature_names(cfg)), 2)
    assert "hil_sim.scenarios" not in info["source"]
    assert set(info["samples_by_manoeuvre"]) == {"recorded"} and info["samples"] > 300


@pytest.mark.slow
def test_the_brake_recipe_trains_and_exports_from_a_recording_alone(brake_recording, tmp_path):
    from export.recipes import brake_pressure

    cfg = brake_pressure.RecipeConfig.tiny()
    cfg.val_runs = 1
    info = _trained_from_log_alone(brake_pressure, cfg, brake_recording[1], tmp_path / "from_log.edgebundle",
                                   len(brake_pressure.FEATURE_NAMES), 1)
    assert "run_ev_cycles" not in info["source"] and info["recorded_samples"] > 1000


def test_the_logged_traction_runs_are_the_apps_raw_channels_the_devices_features_and_the_rigs_labels(
        traction_recordings):
    from edge.apps.traction_features import features_of_run
    from export.recipes.traction_loss import logged_runs

    labels = []
    for live, directory in traction_recordings:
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
    runs = logged_runs([d for _live, d in traction_recordings])
    assert len(runs) == sum(len(logged_runs([d])) for _live, d in traction_recordings)
    labels = np.concatenate(labels)
    assert set(np.unique(labels)) == {0, 2, 3}                            # GRIP, LOCKUP, POWEROVER


@pytest.mark.parametrize("task", ["vehicle", "tyre_load"])
def test_the_logged_hybrid_rows_carry_the_apps_own_physics_and_the_reference_truth(task, hybrid_recording,
                                                                                    tyre_recording):
    from export.recipes.hybrid_estimator import logged_table, task_layout

    live, directory = hybrid_recording if task == "vehicle" else tyre_recording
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
def test_the_traction_recipe_trains_and_exports_three_bundles_from_recordings_alone(traction_recordings, tmp_path):
    from edge.runtime import load
    from export.recipes import traction_loss

    cfg = traction_loss.RecipeConfig.tiny()
    cfg.from_log, cfg.simulate = tuple(d for _live, d in traction_recordings), False
    result = traction_loss.build(cfg, tmp_path)
    info = result.manifests["single"]["training"]["dataset"]
    assert "recorded CAN logs" in info["source"] and "hil_sim.scenarios.traction (" not in info["source"]
    assert info["vehicles"] == ["recorded"] and info["recorded_runs"] >= 2
    with load(result.bundles["single"], backend="tflite") as model:
        logits = model(np.ones((1, 20, 29), dtype=np.float32))
        assert logits.shape == (1, 6) and np.isfinite(logits).all()


@pytest.mark.slow
@pytest.mark.parametrize("task", ["vehicle", "tyre_load"])
def test_the_hybrid_recipe_trains_and_exports_from_a_recording_alone(task, hybrid_recording, tyre_recording, tmp_path):
    from export.recipes import hybrid_estimator

    cfg = hybrid_estimator.RecipeConfig.tiny(task)
    layout = hybrid_estimator.task_layout(task)
    info = _trained_from_log_alone(hybrid_estimator, cfg, (hybrid_recording if task == "vehicle" else tyre_recording)[1],
                                   tmp_path / "from_log.edgebundle", (1, cfg.window, len(layout["features"])),
                                   len(layout["outputs"]))
    assert "seed 003" not in info["source"] and info["recorded_samples"] == info["samples"] > 700
