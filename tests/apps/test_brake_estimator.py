"""The EV brake-pressure estimator: the shipped bundle on a fresh held-out drive cycle, the app in
lockstep HIL over edge_sim against the model run offline on features recomputed from the decoded
signals, and its failsafe under CAN faults, NaN inputs and signals outside the trained range."""

from __future__ import annotations

import os

import numpy as np
import pytest

pytest.importorskip("can")
pytest.importorskip("cantools")

import edge.runtime  # noqa: E402
from edge.apps.brake_estimator import SLOT_FIELDS, BrakeEstimator, open_brake_estimator  # noqa: E402
from edge.apps.brake_features import WindowFeatures  # noqa: E402
from edge.errors import EdgeValueError  # noqa: E402
from hil_sim.faults import Fault, FaultSchedule  # noqa: E402
from tests.apps import _can_app  # noqa: E402

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
BUNDLE = os.path.join(REPO, "models", "brake_pressure.edgebundle")
SIGNALS = ["vehicle_speed_mps", "motor_speed_rpm", "motor_torque_nm", "battery_voltage_v", "battery_current_a", "soc_pct"]
DBC_STEP_MPA = 1e-4   # EV_BRAKE_ESTIMATE.BrakePressure resolution
WARM_UP = 50          # the shipped bundle's longest window, samples

# Bounds through INT8 TFLite. The shipped bundle measured 0.061 MPa RMSE / R² 0.994 over its four
# held-out cycles (models/README.md) and 0.045 MPa over the first 60 s of cycle 1011 in the HIL; a
# model that learnt nothing (the tiny recipe's: ≈ 1 MPa) fails them.
RMSE_BOUND_MPA = 0.09
R2_BOUND = 0.985


def test_app_modules_import_only_numpy_and_stdlib(heavy_imports):
    assert heavy_imports("edge.apps.brake_estimator", "edge.apps.brake_features") == []


def test_shipped_bundle_meets_bound_on_a_fresh_noise_draw_of_a_held_out_cycle(model):
    from export.recipes.brake_pressure import FEATURE_NAMES, RecipeConfig, cycle_features, regression_figures

    manifest = model.manifest.raw
    assert manifest["rate_hz"] == 100
    spec = manifest["inputs"][0]
    assert spec["feature_names"] == list(FEATURE_NAMES) and spec["normalisation"]["kind"] == "minmax"
    held = manifest["training"]["evaluation"]["held_out_cycles"]
    assert held["seed"] == RecipeConfig().eval_seed and held["model_int8.tflite"]["all"]["r2"] > 0.99
    # Cycle 1011 is the recipe's held-out seed; this noise table is a draw it never used (scaled up 20 %).
    cfg = RecipeConfig(noise={"vehicle_speed_kmh": 0.06, "motor_speed_rpm": 2.4, "motor_torque_nm": 0.6,
                              "battery_voltage_v": 0.24, "battery_current_a": 0.36})
    e = cycle_features(1, 40.0, cfg.eval_seed, cfg, tuple(cfg.soc_eval))
    pred = np.array([model(e["x"][i:i + 1])[0, 0] for i in range(len(e["x"]))])
    m = regression_figures(pred, e["y"])
    assert m["rmse_mpa"] < RMSE_BOUND_MPA and m["r2"] > R2_BOUND, m


def test_lockstep_hil_estimates_match_the_model_on_features_recomputed_from_the_decoded_signals(model, can_root):
    from hil_sim.rigs.ev_brake import run_ev_brake_sim

    r = run_ev_brake_sim(model, duration_s=20.0, can_root=can_root, seed=3)
    assert len(r.t_s) == 2000
    assert r.reasons[0].startswith("no frame yet")
    assert not r.valid[:WARM_UP].any() and r.valid[WARM_UP:].all()
    assert all(x.startswith("warming up") for x in r.reasons[1:WARM_UP])
    # The device features, recomputed the naive way from what the app decoded off the bus
    # (a fresh WindowFeatures from cycle 1, the first with frames), through the same artifact.
    offline = edge.runtime.load(BUNDLE, artifact=r.artifact, num_threads=1)
    feats = WindowFeatures.from_names(offline.inputs[0].feature_names)
    assert list(r.signal_names) == SIGNALS
    again = []
    for t in range(1, len(r.t_s)):
        row = feats.push(r.signals[t])
        if feats.ready:
            again.append(float(offline(row[None].copy())[0, 0]))
    np.testing.assert_allclose(r.estimate[r.valid], again, rtol=0, atol=1e-6)
    # What went on the wire (decoded by the ECU) and into the slot is that estimate.
    wire = r.wire[r.valid]
    assert np.all(wire[:, 1] == 1)
    assert np.max(np.abs(wire[:, 0] - np.clip(r.estimate[r.valid], 0, 6))) <= DBC_STEP_MPA / 2 + 1e-9
    np.testing.assert_allclose(r.slot[r.valid][:, 0], r.estimate[r.valid], atol=1e-7)
    assert np.all(r.slot[r.valid][:, 1] == 1.0)
    assert r.metrics["rmse_mpa"] < RMSE_BOUND_MPA and r.metrics["r2"] > R2_BOUND, r.metrics
    assert r.app_stats["estimates"] == int(r.valid.sum()) and r.loop.overruns == 0


def test_frame_loss_resets_the_windows_never_runs_the_model_on_stale_input_and_recovers(model, can_root, recording):
    from hil_sim.rigs.ev_brake import run_ev_brake_sim

    recorder = recording(model)
    faults = FaultSchedule([Fault("can_frame_loss", onset_s=14.0, duration_s=0.3, target="EV_DRIVE", magnitude=1.0)])
    r = run_ev_brake_sim(recorder, duration_s=16.0, can_root=can_root, faults=faults, seed=3)
    t = np.round(r.t_s, 6)
    reasons = np.array(r.reasons, dtype=object)
    stale = np.array([x.startswith("stale input") for x in reasons])
    # 1.5 periods: the first cycle without a new EV_DRIVE frame is already stale (no value held over)
    first, last = t[stale].min(), t[stale].max()
    assert 14.0 <= first <= 14.02 and 14.29 <= last <= 14.31 and stale[(t >= first) & (t <= last)].all()
    assert all("vehicle_speed_mps" in x and "battery" not in x for x in reasons[stale])
    # After the fault the windows refill: exactly WARM_UP - 1 warming-up cycles, then valid again.
    after = np.flatnonzero(t > last)
    assert not r.valid[after[:WARM_UP - 1]].any() and all(x.startswith("warming up") for x in reasons[after[:WARM_UP - 1]])
    assert r.valid[after[WARM_UP - 1:]].all()
    # Only the valid cycles ran the model, on finite inputs.
    assert len(recorder.calls) == int(r.valid.sum()) and all(np.isfinite(c).all() for c in recorder.calls)
    # On the wire the last valid estimate is held, flagged invalid; the slot carries NaN, valid 0.
    invalid = (t >= first) & ~r.valid & (t > 1.0)
    held_from = np.flatnonzero(t < first)[-1]
    assert r.valid[held_from]
    assert np.all(r.wire[invalid][:, 1] == 0)
    assert np.max(np.abs(r.wire[invalid][:, 0] - np.clip(r.estimate[held_from], 0, 6))) <= DBC_STEP_MPA / 2 + 1e-9
    assert np.isnan(r.slot[invalid][:, 0]).all() and np.all(r.slot[invalid][:, 1] == 0.0)
    assert r.app_stats["recoveries"] == 1 and r.app_stats["invalid_events"] == 2
    assert r.can_stats["ecu_lost"] == 30


def test_a_nan_signal_is_never_fed_to_the_model_and_the_estimate_is_flagged(model, can_root, recording):
    from hil_sim.rigs.ev_brake import run_ev_brake_sim

    recorder = recording(model)

    def nan_current(app, plant, t_s):
        # The CanSource's table holds a NaN current on 5.00–5.05 s (a decoder returning NaN).
        if 5.0 - 1e-9 <= t_s < 5.05 - 1e-9:
            source = app.source
            original = source.features

            def features(out=None):
                values, stale = original(out)
                values[SIGNALS.index("battery_current_a")] = np.nan
                return values, stale

            source.features = features
        elif "features" in vars(app.source):
            del app.source.features

    r = run_ev_brake_sim(recorder, duration_s=6.0, can_root=can_root, seed=3, step_hook=nan_current)
    t = np.round(r.t_s, 6)
    nan = (t >= 5.0) & (t < 5.05)
    assert nan.sum() == 5 and not r.valid[nan].any()
    assert all(x == "non-finite input battery_current_a" for x in np.array(r.reasons, dtype=object)[nan])
    assert not r.valid[(t >= 5.05) & (t < 5.05 + (WARM_UP - 1) / 100 - 1e-9)].any() and r.valid[t >= 5.54 - 1e-9].all()
    assert len(recorder.calls) == int(r.valid.sum()) and all(np.isfinite(c).all() for c in recorder.calls)
    assert np.isnan(r.slot[nan][:, 0]).all() and np.all(r.wire[nan][:, 1] == 0)


def test_a_battery_outside_the_trained_range_gives_no_estimate(model, can_root, recording):
    from hil_sim.rigs.ev_brake import run_ev_brake_sim

    recorder = recording(model)
    r = run_ev_brake_sim(recorder, duration_s=2.0, can_root=can_root, seed=3, soc0=0.02)  # trained on ≥ 19 % SoC
    assert not r.valid.any() and recorder.calls == []
    assert r.reasons[0].startswith("no frame yet")
    assert all(x.startswith("outside the trained range: soc_pct = 2 (trained 10") for x in r.reasons[1:]), r.reasons[-1]
    assert r.app_stats["reasons"]["outside trained range"] == len(r.t_s) - 1


def test_bus_off_flags_invalid_and_recovers_after_the_windows_refill(model, can_root):
    from hil_sim.rigs.ev_brake import run_ev_brake_sim

    faults = FaultSchedule([Fault("bus_off", onset_s=2.0, duration_s=0.4, target="ev_ecu")])
    r = run_ev_brake_sim(model, duration_s=4.0, can_root=can_root, faults=faults, seed=3)
    t = np.round(r.t_s, 6)
    assert not r.valid[(t >= 2.0) & (t < 2.4 + (WARM_UP - 1) / 100)].any()
    assert r.valid[t >= 2.5 + (WARM_UP - 1) / 100].all()
    assert r.can_stats["source"]["bus_off_events"] == 1 and r.can_stats["source"]["recoveries"] == 1
    assert r.app_stats["recoveries"] == 1


def test_app_refuses_a_mapping_without_the_models_signals_and_a_foreign_rate(model):
    from edge.drivers.can_source import CanSource
    from hil_sim.devices.can_node import load_vehicle_db, vehicle_mapping

    full = vehicle_mapping("ev_dyno")
    with _can_app.silent_bus("evb-refuse") as bus:
        _can_app.assert_refuses_mappings_lacking(BrakeEstimator, model, bus, full, feature="soc_pct",
                                                 output="estimate_valid")
        with pytest.raises(EdgeValueError, match="running windows"):
            BrakeEstimator(model, CanSource(bus, load_vehicle_db(), full), rate_hz=50.0)
        with open_brake_estimator(model, bus, full, db=load_vehicle_db()) as app:
            _can_app.assert_waits_for_the_first_frame(app, SLOT_FIELDS, 100.0, "pressure_mpa")
        app.close()  # safe twice


def test_edge_run_ev_brake_sim_command(sim_command):
    summary = sim_command("ev-brake", BUNDLE, "--duration", "3")
    assert summary["cycles"] == 300 and summary["valid_cycles"] == 300 - WARM_UP
    assert summary["metrics_over_valid_cycles"]["rmse_mpa"] < RMSE_BOUND_MPA
