"""The van's cross-vehicle test (issue 16): which vehicles it runs on, and how the goals are judged."""

from __future__ import annotations

from export.recipes.roll_sideslip_cross import evaluation_vehicles, goals, tables


def test_in_family_vehicles_are_fresh_draws_inside_the_family_and_held_out_ones_outside():
    from export.recipes.roll_sideslip import AcrossVehiclesConfig, family_draws
    from hil_sim.scenarios.vehicle_family import HELD_OUT_VEHICLES, TRAINING_FAMILY

    sets = evaluation_vehicles()
    assert set(sets["held_out"]) == set(HELD_OUT_VEHICLES) and "van" in sets["in_family"]
    trained = family_draws(AcrossVehiclesConfig())
    assert len(trained) == 6
    fresh = [v for name, v in sets["in_family"].items() if name != "van"]
    assert len(fresh) == 3 and not any(v in trained for v in fresh)
    assert all(v.mass_kg <= TRAINING_FAMILY.axes["curb_mass_kg"][1] + TRAINING_FAMILY.axes["payload_kg"][1] for v in fresh)


def _run(int8_roll, int8_beta, truth_beta, kinematic, kf, stable=True):
    return {"samples": 100, "stable": stable, "truth_rms_deg": {"roll": 1.0, "sideslip": truth_beta},
            "baselines": {"roll": {"zero": 1.0, "roll_gradient": 0.2},
                          "sideslip": {"zero": truth_beta, "kinematic": kinematic, "single_track_kf": kf}},
            "int8": {"roll": int8_roll, "sideslip": int8_beta}, "fp32": {"roll": int8_roll, "sideslip": int8_beta}}


def test_goals_count_each_miss_and_skip_unstable_runs():
    results = {"in_family": {"van": {"a": _run(0.05, 0.10, 0.5, 0.3, 0.2), "b": _run(0.2, 0.10, 0.5, 0.3, 0.05)}},
               "held_out": {"x": {"a": _run(0.05, 0.30, 0.5, 0.4, 0.4), "spin": _run(3.0, 30.0, 30.0, 20, 20, False)}}}
    g = goals(results)
    assert g["runs_checked"] == 3 and g["runs_missed"] == 2
    by = {(m["vehicle"], m["manoeuvre"]): m["why"] for m in g["misses"]}
    assert len(by[("van", "b")]) == 2  # roll above 0.15 and sideslip not below the Kalman filter's 0.05
    assert by[("x", "a")] == ["sideslip 0.300 > half the truth's RMS 0.250"]
    text = tables({"results": results, "goals": g})
    assert "unstable: not scored" in text and "2 of 3 met" not in text and "1 of 3 met" in text


def test_the_fallback_row_is_the_network_or_the_filter_by_the_apps_rule_and_its_goals_count_ties():
    import os

    import edge.runtime
    from edge.apps.vehicle_baselines import SideslipFallback
    from export.recipes.roll_sideslip import RecipeConfig
    from export.recipes.roll_sideslip_cross import FALLBACK, score_run
    from hil_sim.plants.vehicle import VAN
    from hil_sim.scenarios.van import add_sensor_noise, evaluation_manoeuvres, seed000_dataset

    bundle = os.path.join(os.path.dirname(__file__), "..", "..", "models", "roll_sideslip.edgebundle")
    model = edge.runtime.load(bundle, artifact="model_int8.tflite", num_threads=1)
    data = add_sensor_noise(seed000_dataset(evaluation_manoeuvres(VAN, ["dlc_left_40kmh_mu1.0"]).values(), 50.0,
                                            stable_only=False), seed=4321)
    cfg = RecipeConfig()
    always = score_run(cfg, {"int8": model}, None, data, SideslipFallback(1e9))
    never = score_run(cfg, {"int8": model}, None, data, SideslipFallback(1e-12))
    chosen = score_run(cfg, {"int8": model}, None, data, SideslipFallback())
    assert always[FALLBACK]["on_baseline"] == 1.0 and never[FALLBACK]["on_baseline"] == 0.0
    assert always[FALLBACK]["sideslip"] == always["baselines"]["sideslip"]["single_track_kf"]
    assert never[FALLBACK]["sideslip"] == never["int8"]["sideslip"]
    assert 0.0 < chosen[FALLBACK]["on_baseline"] and chosen[FALLBACK]["roll"] == chosen["int8"]["roll"]
    g = goals({"in_family": {"van": {"dlc": always}}}, FALLBACK)
    assert g["runs_below_best_baseline"] == 0 and g["runs_not_worse_than_best_baseline"] == 1  # a tie: the baseline
