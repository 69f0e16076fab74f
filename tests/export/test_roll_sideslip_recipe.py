"""The roll + sideslip recipe: end to end on a tiny grid, its metrics recomputed here, its training
deterministic, and the seed-000 scenario grid as the table gives it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from edge.apps.brake_features import WindowFeatures
from export.recipes.roll_sideslip import (
    FEATURES,
    Datasets,
    RecipeConfig,
    build,
    calibration_rows,
    feature_names,
    results_table,
    torch_predict,
    train,
)

MODEL_FILES = ("model.onnx", "model_int8.onnx", "model_fp32.tflite", "model_int8.tflite")


def test_table1_grid_is_the_seeds():
    from hil_sim.scenarios.van import TABLE1, training_manoeuvres

    dlc, jturn, sine = training_manoeuvres()
    c = dlc.conditions
    listed = c["in_table"] > 0.5
    # Table 1: 6 + 11 + 11 left and right DLC speeds, minus the 40 km/h left DLC on μ 1.0 it omits.
    assert int(listed.sum()) == 2 * (6 + 11 + 11) - 1
    gap = (c["speed_kmh"] == 40) & (c["mu"] == 1.0) & (c["direction"] > 0)
    assert not listed[gap].any()
    assert not listed[(c["mu"] == 0.3) & (c["speed_kmh"] > 70)].any()
    assert jturn.batch == len(TABLE1["jturn_speeds_kmh"]) * 5 * 3 * 2 and sine.batch == 8


def small_datasets(n: int = 600, seed: int = 0) -> Datasets:
    rng = np.random.default_rng(seed)
    x = rng.normal([0, 0, 0, 0, 0, 15], [1, 2, 0.05, 0.1, 0.02, 5], size=(n, 6))
    y = np.stack([0.012 * x[:, 1] + 0.05 * x[:, 2], 0.3 * x[:, 4] - 0.02 * x[:, 3]], axis=1)
    return Datasets(x[:500], y[:500], x[500:], y[500:], {}, {})


def test_training_is_deterministic_and_keeps_the_best_epoch():
    cfg = RecipeConfig(epochs=3, batch_size=64, lr=3e-3)
    data = small_datasets()
    a, b = train(cfg, data), train(cfg, data)
    for (ka, va), (kb, vb) in zip(a.module.state_dict().items(), b.module.state_dict().items(), strict=True):
        assert ka == kb and bool((va == vb).all()), ka
    assert a.best_epoch == int(np.argmin(a.history["val_loss"]))
    assert np.array_equal(torch_predict(a, data.x_val), torch_predict(b, data.x_val))


def test_calibration_rows_hold_every_extreme():
    data = small_datasets()
    rows = calibration_rows(RecipeConfig(calibration_samples=50), data)
    for a in (data.x_train, data.y_train):
        assert set(np.argmin(a, axis=0)) <= set(rows) and set(np.argmax(a, axis=0)) <= set(rows)


@pytest.mark.slow
def test_tiny_recipe_end_to_end(tmp_path):
    pytest.importorskip("onnx2tf")
    pytest.importorskip("ai_edge_litert")
    import edge.runtime
    from edge.bundle import read_bundle
    from hil_sim.plants.vehicle import VAN
    from hil_sim.scenarios.van import add_sensor_noise, angle_error_metrics, evaluation_manoeuvres, seed000_dataset

    cfg = RecipeConfig.tiny()
    out = tmp_path / "rs.edgebundle"
    result = build(cfg, out, command="test")
    bundle = read_bundle(out)
    raw = bundle.manifest.raw
    assert {a["file"] for a in raw["artifacts"]} >= set(MODEL_FILES)
    names = raw["inputs"][0]["feature_names"]
    assert names == list(feature_names(cfg)) and names[:6] == list(FEATURES) and raw["rate_hz"] == 50
    assert "ay_mps2.mean[10]" in names and "road_wheel_angle_rad.std[25]" in names and len(names) == 25
    assert names[6:9] == ["roll_gradient_rad", "kinematic_sideslip_rad", "kf_sideslip_rad"]
    assert raw["outputs"][0]["feature_names"] == ["roll_residual_rad", "sideslip_residual_rad"]
    assert raw["training"]["vehicle_envelope"]["family"]["axes"]["curb_mass_kg"] == [1100.0, 2600.0]
    assert set(raw["training"]["dataset"]["samples_by_vehicle"]) == {"van", "road_vehicles_0"}
    assert "envelope" in raw["inputs"][0]
    prov = raw["provenance"]
    assert prov["seeds"] == {"noise": 1, "evaluation_noise": 2, "split": 0, "torch": 0}
    assert prov["recipe"]["config"]["epochs"] == cfg.epochs and len(prov["dataset_sha256"]) == 64
    assert raw["provenance"]["weights"]["sha256"]
    ev = raw["training"]["evaluation"]
    (name,) = cfg.evaluation
    entry = ev["manoeuvres"][name]
    for key in ("torch_fp32", *MODEL_FILES):
        for out_name in ("roll", "sideslip"):
            assert np.isfinite(entry[key][out_name]["rmse_deg"]) and entry[key][out_name]["max_abs_deg"] >= entry[key][out_name]["rmse_deg"]
    # Recompute the INT8 TFLite figure here: simulate the held-out run again (deterministic), add
    # the recipe's evaluation noise draw, run the bundle through the runtime.
    clean = seed000_dataset(evaluation_manoeuvres(VAN, [name]).values(), 50.0, stable_only=False)
    noisy = add_sensor_noise(clean, seed=cfg.eval_noise_seed)
    # the device's baselines and window computation over the raw signals; only rows with full windows are scored
    from edge.apps.vehicle_baselines import BaselineSignals, baselines_over_runs

    b = BaselineSignals.from_record(raw["training"]["baselines"])
    base = baselines_over_runs(b.constants, b.dt_s, noisy["run"], noisy)
    signals = np.stack([*(noisy[f] for f in FEATURES), base["roll"]["roll_gradient"], base["sideslip"]["kinematic"],
                        base["sideslip"]["single_track_kf"]], axis=1)
    rows, ready = WindowFeatures.from_names(names, batch=1).compute(signals[None])
    x = rows[0][ready[0]].astype(np.float32)
    y = np.stack([clean["true_roll_rad"], clean["true_sideslip_rad"]], axis=1)[ready[0]]
    assert len(x) == entry["samples"] == len(clean["t_s"]) - 24
    model = edge.runtime.load(out, artifact="model_int8.tflite", num_threads=1)
    adds = np.stack([base["roll"]["roll_gradient"], base["sideslip"]["single_track_kf"]], axis=1)[ready[0]]
    pred = np.array([np.array(model(x[i:i + 1]))[0] for i in range(len(x))]) + adds
    again = angle_error_metrics(pred, y)
    for out_name in ("roll", "sideslip"):
        assert again[out_name]["rmse_deg"] == pytest.approx(entry["model_int8.tflite"][out_name]["rmse_deg"], rel=1e-6)
    table = results_table(result.manifest)
    assert name in table and "seed 000 table3" in table


def test_model_rows_restart_the_windows_at_every_run_and_match_a_direct_computation():
    from export.recipes.roll_sideslip import AcrossVehiclesConfig, model_rows

    names = feature_names(AcrossVehiclesConfig())
    rng = np.random.default_rng(4)
    raw = rng.normal(size=(130, 9))  # the six signals and the three baselines
    run = np.repeat([3, 5], [70, 60])
    rows, ready = model_rows(names, raw, run)
    assert (ready == np.r_[np.arange(70) >= 24, np.arange(60) >= 24]).all()
    assert np.isfinite(rows).all()
    # the second run's rows are what a fresh stream over that run alone gives (nothing carried over)
    alone, _ = WindowFeatures.from_names(names, batch=1).compute(raw[None, 70:])
    np.testing.assert_array_equal(rows[70:], alone[0])
    # and one window statistic by hand: the 0.5 s mean of the yaw rate at the run's last sample
    col = names.index("yaw_rate_rads.mean[25]")
    assert rows[-1, col] == pytest.approx(raw[-25:, FEATURES.index("yaw_rate_rads")].mean(), abs=1e-6)
    # the seed's instantaneous model: no windows, every row ready
    six = feature_names(RecipeConfig(windows=(), baseline_inputs=False, residual=False))
    rows6, ready6 = model_rows(six, raw[:, :6], run)
    assert six == FEATURES and ready6.all() and np.allclose(rows6, raw[:, :6], atol=1e-6)


def test_the_recipe_build_hands_the_configs_calibration_clip_to_the_export(monkeypatch, tmp_path):
    """RegressionRecipe.build passes cfg.calibration_clip_sigma to ExportOptions (the van's 2.1.0 gate
    depends on it: unclipped, its U8U8 sideslip peak misses the gate), and the shipped bundle records it."""
    import export.recipes.shared as shared
    from edge.bundle import read_bundle
    from export.recipes.roll_sideslip import RECIPE

    seen = {}

    def export_trained(*_args, options, **_kwargs):
        seen["clip"] = options.calibration_clip
        return "exported"

    monkeypatch.setattr(shared, "export_trained", export_trained)
    data = small_datasets()
    data.info["sha256_inputs_targets"] = "0" * 64
    stubs = dict(build_datasets=lambda cfg, progress: data, train=lambda cfg, d, progress: type("T", (), {"module": None}),
                 export_sets=lambda cfg, d: ({"features": d.x_train[:64]}, {"features": d.x_val[:32]}),
                 spec_dict=lambda cfg, trained, d: {}, evaluator=lambda cfg, trained, d: None)
    recipe = dataclasses.replace(RECIPE, **stubs)
    for clip in (8.0, None):
        assert recipe.build(RecipeConfig(calibration_clip_sigma=clip), tmp_path / "b.edgebundle") == "exported"
        assert seen["clip"] == clip
    assert RecipeConfig().calibration_clip_sigma == 8.0
    artifacts = read_bundle("models/roll_sideslip.edgebundle").manifest.raw["artifacts"]
    assert {a["file"]: a["quantisation"].get("calibration_clip") for a in artifacts if "quantisation" in a} == {
        "model_int8.onnx": 8.0, "model_int8.tflite": 8.0}
