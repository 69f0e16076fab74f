"""The traction-loss recipe: its metrics and threshold tuning on hand-made cases, and the tiny build end
to end (three bundles, the two-stage threshold carried by stage 1, evaluation in the manifests)."""

from __future__ import annotations

import numpy as np
import pytest

from export.recipes.traction_loss import classification_report, softmax, tune_threshold, two_stage_predict
from hil_sim.scenarios.traction import CLASSES


def test_classification_report_counts_false_negatives_fp_rate_and_ttd():
    labels = np.array([0, 0, 0, 2, 2, 2, 0, 0])
    pred = np.array([0, 2, 2, 2, 0, 2, 0, 4])
    r = classification_report(pred, labels, CLASSES, runs=np.zeros(8, int))
    assert r["accuracy"] == pytest.approx(4 / 8)
    assert r["false_negatives"] == 1 and r["grip_fp_rate"] == pytest.approx(3 / 5)
    assert r["confusion"][2][0] == 1 and r["confusion"][0][2] == 2
    assert r["time_to_detect"] == {"events": 1, "detected": 1, "missed": 0, "mean_s": pytest.approx(-0.1),
                                   "median_s": pytest.approx(-0.1)}
    # macro F1 over the classes that occur: GRIP, LOCKUP and the falsely predicted LIFTOFF
    assert set(r["f1"]) == {"GRIP", "LOCKUP", "LIFTOFF"} and r["f1"]["LIFTOFF"] == 0.0


def test_threshold_tuning_uses_the_seeds_score_and_two_stage_combines_the_stages():
    p = np.array([0.1, 0.3, 0.55, 0.6, 0.9, 0.95])
    is_event = np.array([False, False, False, True, True, True])
    t, sweep = tune_threshold(p, is_event, [0.2, 0.5, 0.58, 0.7])
    assert t == 0.58 and max(s["score"] for s in sweep) == pytest.approx(1.0)
    s1 = np.log(np.array([[0.8, 0.2], [0.3, 0.7]]))
    s2 = np.array([[5.0, 0, 0, 0, 0], [0, 0, 0, 4.0, 0]])
    assert two_stage_predict(s1, s2, 0.5).tolist() == [0, 4]
    assert two_stage_predict(s1, s2, 0.1).tolist() == [1, 4]
    np.testing.assert_allclose(softmax(s1), [[0.8, 0.2], [0.3, 0.7]])


@pytest.mark.slow
def test_tiny_recipe_builds_three_bundles_with_the_threshold_and_evaluation(tmp_path):
    pytest.importorskip("onnx2tf")
    from edge.bundle import read_bundle
    from export.recipes.traction_loss import BUNDLES, RecipeConfig, build, results_table

    result = build(RecipeConfig.tiny(), tmp_path)
    manifests = {k: read_bundle(p).manifest.raw for k, p in result.bundles.items()}
    assert set(manifests) == set(BUNDLES)
    assert manifests["single"]["outputs"][0]["class_labels"] == list(CLASSES)
    assert manifests["stage1"]["outputs"][0]["class_labels"] == ["GRIP", "EVENT"]
    assert manifests["stage2"]["outputs"][0]["class_labels"] == list(CLASSES[1:])
    two = manifests["stage1"]["training"]["two_stage"]
    assert 0 < two["threshold"] < 1 and two["stage2_bundle"] == BUNDLES["stage2"]
    ev = manifests["stage2"]["training"]["evaluation"]["models"]
    assert {"torch_fp32", "model.onnx", "model_int8.tflite"} <= set(ev)
    assert "false_negative_change" in ev["model_int8.tflite"] and "single_stage_false_negatives" in ev["model.onnx"]
    assert manifests["single"]["inputs"][0]["shape"] == [1, 20, 29]
    assert "two-stage GRU" in results_table(manifests)
    assert manifests["single"]["training"]["dataset"]["vehicle_family"]["family"] == "traction_cars"
    assert len(manifests["single"]["training"]["dataset"]["vehicles"]) == 2     # FORMULA_STUDENT + 1 draw

    from export.recipes.traction_cross_car import cross_car_table, evaluate_cars
    from hil_sim.plants.vehicle import FORMULA_STUDENT
    from hil_sim.scenarios.traction import TINY_GRID
    from hil_sim.scenarios.vehicle_family import TRACTION_HELD_OUT_CARS

    cars = {"fs": (FORMULA_STUDENT, "nominal"), "saloon": (TRACTION_HELD_OUT_CARS["light_rwd_saloon"], "held-out")}
    report = evaluate_cars(tmp_path, cars, grid={"lockup": TINY_GRID["lockup"]})
    for name in cars:
        for detector in ("single", "two_stage"):
            for precision in ("FP32", "INT8"):
                m = report["cars"][name]["detectors"][detector][precision]
                assert 0 <= m["grip_fp_rate"] <= 1 and m["time_to_detect"]["events"] >= 1
                assert 0 <= m["published_state"]["grip_fp_rate"] <= 1
    assert report["cars"]["fs"]["detectors"]["single"]["FP32"]["windows"] == 101
    assert "| saloon | held-out | two-stage | INT8 |" in cross_car_table(report)
    # a directory with the single stage alone evaluates that detector alone
    import shutil

    from export.recipes.traction_cross_car import detectors_in

    alone = tmp_path / "single_only"
    alone.mkdir()
    shutil.copy(result.bundles["single"], alone)
    assert detectors_in(alone) == ("single",) and detectors_in(tmp_path) == ("single", "two_stage")
    only = evaluate_cars(alone, {"fs": cars["fs"]}, grid={"lockup": TINY_GRID["lockup"]})
    assert set(only["cars"]["fs"]["detectors"]) == {"single"}


def test_per_car_report_counts_grip_false_alarms_per_scenario_recall_and_ttd():
    from export.recipes.traction_cross_car import per_car_report

    # run 0 (braking): 4 GRIP windows, one called LOCKUP; run 1 (lockup): GRIP, then 3 LOCKUP windows, 2 called
    labels = np.array([0, 0, 0, 0, 0, 2, 2, 2])
    pred = np.array([0, 2, 0, 0, 0, 0, 2, 3])
    runs = np.array([0, 0, 0, 0, 1, 1, 1, 1])
    r = per_car_report(pred, labels, runs, ["braking", "lockup"], flagged=np.array([0, 0, 0, 0, 0, 0, 1, 0], bool))
    assert r["grip_fp_rate"] == pytest.approx(1 / 5)
    assert r["grip_fp_rate_by_scenario"] == {"braking": {"grip_windows": 4, "grip_fp_rate": pytest.approx(0.25)},
                                             "lockup": {"grip_windows": 1, "grip_fp_rate": 0.0}}
    assert r["event_recall"] == pytest.approx(2 / 3)          # any event class counts as called
    assert r["class_accuracy_on_events"] == pytest.approx(1 / 3)
    assert r["time_to_detect"] == {"events": 1, "detected": 1, "missed": 0, "mean_s": pytest.approx(0.05),
                                   "median_s": pytest.approx(0.05)}
    assert r["out_of_envelope"] == pytest.approx(1 / 8)


def test_published_states_debounce_like_the_app_and_restart_after_an_out_of_envelope_window():
    from export.recipes.traction_cross_car import Detector, published_states

    grip, lockup = np.eye(6)[0], np.eye(6)[2]
    # one lone event window (no state), two in a row (LOCKUP from the second), then three calm ones to leave
    p = np.array([grip, lockup, grip, lockup, lockup, lockup, grip, grip, grip, grip])
    det = Detector(p, p.argmax(1), 0.5)
    runs = np.zeros(10, int)
    assert published_states(det, runs, None).tolist() == [0, 0, 0, 0, 2, 2, 2, 2, 0, 0]
    # an out-of-envelope window is UNKNOWN (−1) and the machine starts afresh after it
    flagged = np.zeros(10, bool)
    flagged[4] = True
    assert published_states(det, runs, flagged).tolist() == [0, 0, 0, 0, -1, 0, 0, 0, 0, 0]
    # a new run starts afresh too
    assert published_states(det, np.array([0] * 4 + [1] * 6), None)[4] == 0


def test_train_classifier_scales_the_inverse_frequency_class_weights():
    pytest.importorskip("torch")
    from export.recipes.traction_loss import RecipeConfig, train_classifier
    from export.train import fit_normalisation

    rng = np.random.default_rng(0)
    x = rng.normal(size=(40, 20, 29)).astype(np.float32)
    y = np.array([0] * 30 + [1] * 10)
    cfg = RecipeConfig(hidden=4, epochs=1)
    norm = fit_normalisation(x)
    plain = train_classifier("t", cfg, x, y, x[:8], y[:8], ("GRIP", "EVENT"), norm, lambda _m: None)
    scaled = train_classifier("t", cfg, x, y, x[:8], y[:8], ("GRIP", "EVENT"), norm, lambda _m: None,
                              weight_scale=(1.0, 5.0))
    # 1/frequency: EVENT (10 windows) weighs 3 x GRIP (30); scaled by 5: 15 x; both normalised to mean 1
    assert plain.class_weights[1] / plain.class_weights[0] == pytest.approx(3.0)
    assert scaled.class_weights[1] / scaled.class_weights[0] == pytest.approx(15.0)
    assert np.mean(scaled.class_weights) == pytest.approx(1.0)


def test_a_two_stage_gate_failure_keeps_the_gates_message_and_says_what_is_left(tmp_path, monkeypatch):
    """When stage 1 or 2 misses a gate after the single stage was written, the error keeps the gate's
    failures and hint and says which bundle exists and what to look at before loosening a gate."""
    pytest.importorskip("torch")
    from export.errors import ParityGateError
    from export.recipes import traction_loss as recipe

    rng = np.random.default_rng(0)
    x = rng.normal(size=(8, 20, 29)).astype(np.float32)
    data = recipe.Datasets(x, np.zeros(8, int), x, np.zeros(8, int), x, np.zeros(8, int), np.zeros(8, int),
                           {"sha256": "0" * 64})
    gate = ParityGateError([{"message": "model_int8.tflite: argmax agrees on 79.6%"}], "What to try: more data")

    def fail_stage1(_b):
        raise gate
    monkeypatch.setattr(recipe, "build_datasets", lambda cfg, progress: data)
    monkeypatch.setattr(recipe, "_build_single", lambda b: {})
    monkeypatch.setattr(recipe, "_build_stage1", fail_stage1)
    with pytest.raises(ParityGateError) as caught:
        recipe.build(recipe.RecipeConfig.tiny(), tmp_path)
    err = caught.value
    assert err.failures == gate.failures and err.__cause__ is gate
    text = str(err)
    assert "79.6%" in text and "What to try: more data" in text
    assert "(the single stage, the traction app's default) is written and passed its gates" in text
    assert "calibration_clip_sigma" in text
