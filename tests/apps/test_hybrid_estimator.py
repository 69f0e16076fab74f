"""The cascaded hybrid estimator (S4): its physical models against analytic cases, the shipped bundle in
lockstep HIL over edge_sim against the model run offline, and its failsafe under CAN faults and NaN."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest

from edge.apps.hybrid_physics import (
    GRAVITY_MPS2,
    QuarterCarConstants,
    QuarterCarLoadModel,
    SingleTrackModel,
    VehicleConstants,
    VehiclePhysics,
    quarter_car_over_runs,
    vehicle_physics_over_runs,
)
from edge.errors import EdgeValueError

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
BUNDLE = os.path.join(REPO, "models", "hybrid_estimator.edgebundle")
DT = 0.01
CAR = VehicleConstants(mass_kg=1500.0, yaw_inertia_kgm2=2500.0, cg_to_front_m=1.2, cg_to_rear_m=1.5,
                       cornering_front_n_per_rad=80_000.0, cornering_rear_n_per_rad=90_000.0, ay_sensor_gain=1.08)
CORNER = QuarterCarConstants(sprung_mass_kg=400.0, unsprung_mass_kg=40.0, spring_n_per_m=25_000.0,
                             damper_n_s_per_m=2_000.0, tyre_n_per_m=250_000.0)


# -- physical models: analytic cases ---------------------------------------------------------------

@pytest.mark.parametrize("speed_mps", [8.0, 20.0, 30.0])
def test_single_track_settles_at_the_steady_state_cornering_gain(speed_mps):
    c = CAR
    steer = 0.02
    model = SingleTrackModel(c, DT)
    model.reset(0.0, speed_mps)
    for _ in range(500):  # 5 s: the yaw mode's time constant is ≈ 0.1 s
        beta, r = model.step(steer, speed_mps)
    L, a, b = c.wheelbase_m, c.cg_to_front_m, c.cg_to_rear_m
    K = c.mass_kg / L * (b / c.cornering_front_n_per_rad - a / c.cornering_rear_n_per_rad)
    gain = speed_mps / (L + K * speed_mps ** 2)      # yaw-rate gain r/δ of the textbook bicycle model
    beta_gain = (b - a * c.mass_kg * speed_mps ** 2 / (c.cornering_rear_n_per_rad * L)) / (L + K * speed_mps ** 2)
    assert r == pytest.approx(gain * steer, rel=1e-6)
    assert beta == pytest.approx(beta_gain * steer, rel=1e-6, abs=1e-9)
    # understeer (K > 0): less yaw than the kinematic v·δ/L
    assert K > 0 and r < speed_mps * steer / L


def test_single_track_below_min_speed_is_kinematic_and_reset_is_steady():
    model = SingleTrackModel(CAR, DT)
    beta, r = model.step(0.1, 2.0)
    assert beta == pytest.approx(0.1 * CAR.cg_to_rear_m / CAR.wheelbase_m)
    assert r == pytest.approx(2.0 * 0.1 / CAR.wheelbase_m)
    model.reset(0.02, 20.0)
    before = (model.beta_rad, model.yaw_rate_rads)
    after = model.step(0.02, 20.0)
    np.testing.assert_allclose(after, before, rtol=1e-9)  # the reset state is a fixed point


def test_observer_holds_a_consistent_steady_turn():
    c = CAR
    steer, v = 0.02, 20.0
    physics = VehiclePhysics(c, DT)
    beta_ss, r_ss = c.steady_state(steer, v)
    ay_measured = v * r_ss * c.ay_sensor_gain        # steady turn: a_y = v·r, and the IMU reads it with its gain
    physics.reset(steer, v, ay_measured)
    assert tuple(physics.observer.x) == pytest.approx((beta_ss, r_ss))
    for _ in range(300):
        beta, r = physics.step(steer, v, ay_measured)
    # the model and both measurements agree: nothing moves
    assert r == pytest.approx(r_ss, rel=1e-9) and beta == pytest.approx(beta_ss, rel=1e-9, abs=1e-12)


def test_observer_on_another_vehicle_follows_the_measured_turn_and_does_not_drift():
    """A heavier vehicle with softer front tyres turns less for the same steer: the observer (told the
    constants of CAR) settles near the measured a_y/v, not at its own model's steady state, and stays there."""
    import dataclasses

    steer, v = 0.02, 20.0
    other = dataclasses.replace(CAR, mass_kg=2100.0, yaw_inertia_kgm2=3500.0, cornering_front_n_per_rad=60_000.0)
    _, r_true = other.steady_state(steer, v)
    _, r_model = CAR.steady_state(steer, v)
    ay_measured = v * r_true * CAR.ay_sensor_gain
    physics = VehiclePhysics(CAR, DT)
    physics.reset(steer, v, ay_measured)
    yaw = [physics.step(steer, v, ay_measured)[1] for _ in range(1000)]
    assert abs(yaw[-1] - r_true) < 0.2 * abs(r_true) < abs(r_model - r_true)   # measured, not modelled
    assert yaw[-1] == pytest.approx(yaw[499], rel=1e-6)                         # 5 s → 10 s: no drift


def test_blend_bounds_and_weighs_the_correction():
    from edge.apps.hybrid_estimator import blend_residual

    physics = np.array([[0.01, 0.2], [0.01, 0.2]])
    residual = np.array([[0.001, -0.5], [-0.02, 0.01]])
    out = blend_residual(physics, residual, [0.005, 0.1])
    np.testing.assert_allclose(out, [[0.011, 0.1], [0.005, 0.21]])
    np.testing.assert_allclose(blend_residual(physics, residual, [0.005, 0.1], 0.0), physics)  # no confidence
    np.testing.assert_allclose(blend_residual(physics, residual, [1.0, 1.0], np.array([[0.5], [2.0]])),
                               [[0.0105, -0.05], [-0.01, 0.21]])                              # weight clipped to 1


def test_quarter_car_static_load_and_step_response():
    model = QuarterCarLoadModel(CORNER, DT)
    static = (400.0 + 40.0) * GRAVITY_MPS2
    assert CORNER.static_load_n == pytest.approx(static)
    assert model.step(0.0) == pytest.approx(static)           # at rest on a flat road
    loads = [model.step(0.01) for _ in range(800)]           # a 1 cm step, then 8 s on it
    assert static < loads[0] < static + CORNER.tyre_n_per_m * 0.01  # compressed; the wheel already rose in the step
    assert abs(loads[-1] - static) < 1.0                      # settled: the load is the weight again
    assert max(loads) > static and min(loads) < static        # and it oscillated on the way


def test_quarter_car_model_is_the_plant_without_noise_and_passes_road_noise_times_tyre_stiffness():
    from hil_sim.scenarios.bumps import run_bump_track

    data = run_bump_track([7.0, 11.0], [(0.02, 0.02, 0.02), (0.08, 0.08, 0.08)], track_length_m=22.0)
    est = quarter_car_over_runs(CORNER, DT, data["run"], data["road_height_m"])
    truth = data["true_tyre_load_n"]
    small = data["run"] == 0
    # the same linear structure; the seed grid's worst bump (8 cm at 11 km/h) never lifts the wheel
    assert np.max(np.abs(est - truth)) < 1.0 and truth.min() > 0.0
    # sensor noise on the road height goes straight into F_z = F_static + k_t·(z_r − z_u)
    rng = np.random.default_rng(5)
    noise_m = 0.0005
    noisy = quarter_car_over_runs(CORNER, DT, data["run"], data["road_height_m"] + rng.normal(0, noise_m, len(truth)))
    ratio = np.std(noisy[small] - est[small]) / (CORNER.tyre_n_per_m * noise_m)
    assert 0.8 < ratio < 1.2, ratio


def test_constants_reject_bad_values_and_unknown_keys():
    with pytest.raises(EdgeValueError, match="mass_kg"):
        VehicleConstants(0.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    with pytest.raises(EdgeValueError, match="unknown keys"):
        VehicleConstants.from_dict({**CAR.to_dict(), "wheelbase": 3.0})
    with pytest.raises(EdgeValueError, match="dt_s"):
        SingleTrackModel(CAR, 0.0)


def test_physics_modules_import_only_numpy_and_stdlib(heavy_imports):
    assert heavy_imports("edge.apps.hybrid_physics", "edge.apps.hybrid_estimator") == []


# -- the app in lockstep HIL -------------------------------------------------------------------------

can = pytest.importorskip("can")
pytest.importorskip("cantools")

from edge.apps.hybrid_estimator import SLOT_FIELDS, HybridEstimator, open_hybrid_estimator  # noqa: E402
from tests.apps import _can_app  # noqa: E402

DBC_STEP = 1e-4  # HYBRID_ESTIMATE's SideslipAngle / YawRate resolution


def test_shipped_bundle_records_corrections_their_bounds_the_family_and_the_cross_vehicle_test(model):
    from edge.apps.hybrid_estimator import RESIDUAL_NAMES
    from hil_sim.scenarios.hybrid import cross_vehicle_manoeuvres
    from hil_sim.scenarios.vehicle_family import HELD_OUT_VEHICLES, TRAINING_FAMILY

    raw = model.manifest.raw
    assert raw["rate_hz"] == 100
    assert raw["inputs"][0]["feature_names"][:2] == ["sideslip_pm_rad", "yaw_rate_pm_rads"]
    assert "yaw_rate_rads" not in raw["inputs"][0]["feature_names"]  # the gyro is not an input
    assert list(model.outputs[0].feature_names) == list(RESIDUAL_NAMES)
    physics = raw["training"]["physics"]
    VehicleConstants.from_dict(physics["vehicle"])
    assert all(physics["residual_limits"][n] > 0 for n in RESIDUAL_NAMES)
    assert raw["training"]["dataset"]["family"]["envelope"] == TRAINING_FAMILY.ranges()
    assert raw["inputs"][0]["envelope"]["kind"] == "mahalanobis"
    ev = raw["training"]["evaluation"]
    assert set(ev["cross_vehicle"]["held_out"]) == set(HELD_OUT_VEHICLES)
    assert all(set(per) == set(cross_vehicle_manoeuvres()) for per in ev["cross_vehicle"]["held_out"].values())
    # the closed-loop physics does not drift: on the VAN's lane change its yaw rate is a tenth of the truth's RMS
    iso = ev["runs"]["iso_dlc_90kmh"]["with_sensor_noise"]["yaw_rate"]
    assert iso["physics"] < 0.1 * iso["zero"]


def test_lockstep_hil_matches_the_model_and_the_physics_run_offline(model, can_root, recording):
    from hil_sim.rigs.hybrid import run_hybrid_sim

    recorder = recording(model)
    r = run_hybrid_sim(recorder, "iso_dlc_90kmh", can_root=can_root, seed=3, duration_s=4.0)
    window = recorder.inputs[0].shape[1]
    assert len(r.t_s) == 400
    # first cycle: no frame; then the window fills for window - 1 cycles; valid from then on
    assert r.reasons[0].startswith("no frame yet") and not r.valid[:window].any() and r.valid[window:].all()
    assert r.physics_resets == 1 and len(recorder.calls) == int(r.valid.sum())
    # the physics the app ran equals the dataset builder's over the decoded sensors (one code path)
    names = list(model.manifest.raw["training"]["physics"]["vehicle"])
    assert names  # constants came from the bundle
    from hil_sim.devices.can_node import vehicle_mapping

    feats = list(vehicle_mapping("hybrid").features)
    s = r.sensors[1:]
    nis = np.empty(len(s))
    beta, yaw = vehicle_physics_over_runs(
        VehicleConstants.from_dict(model.manifest.raw["training"]["physics"]["vehicle"]), DT, np.zeros(len(s)),
        s[:, feats.index("road_wheel_angle_rad")], s[:, feats.index("vx_mps")], s[:, feats.index("ay_mps2")], nis=nis)
    np.testing.assert_allclose(r.physics[1:, 0], beta, rtol=0, atol=1e-12)
    np.testing.assert_allclose(r.physics[1:, 1], yaw, rtol=0, atol=1e-12)
    # the model saw exactly the window of [physics, sensors] rows, the last row being this cycle's
    last = recorder.calls[-1][0]
    np.testing.assert_allclose(last[-1, :2], r.physics[-1], atol=1e-6)
    np.testing.assert_allclose(last[:, 0], r.physics[-window:, 0], atol=1e-6)
    # the estimate is the physics plus the network's bounded correction weighted by the confidence gate,
    # through blend_residual and ConsistencyGate stepped on each valid cycle (one unbroken run here)
    from edge.apps.hybrid_estimator import RESIDUAL_NAMES, ConsistencyGate, InnovationGate, blend_residual

    names = list(model.outputs[0].feature_names)
    limits = [model.manifest.raw["training"]["physics"]["residual_limits"][n] for n in RESIDUAL_NAMES]
    residual = np.array([np.asarray(model(c.astype(np.float32)))[0, [names.index(n) for n in RESIDUAL_NAMES]]
                         for c in recorder.calls])
    physics = r.physics[r.valid]
    corrected = blend_residual(physics, residual, limits)
    features = list(model.inputs[0].feature_names)
    gate = ConsistencyGate(DT)
    weights = np.array([gate.step(*physics[i], *corrected[i], float(c[0, -1, features.index("ay_mps2")]),
                                  float(c[0, -1, features.index("vx_mps")])) for i, c in enumerate(recorder.calls)])
    assert weights.min() < 1.0  # the gate acted on this run, so the check below is not the ungated one
    # ... and the innovation gate, its NIS average updated on every cycle the physics stepped: the smaller weight
    innovation_gate, innovation = InnovationGate(DT), []
    for k in range(len(s)):
        innovation_gate.update(float(nis[k]))
        innovation.append(innovation_gate.weights())
    innovation = np.array(innovation)[r.valid[1:]]
    assert np.any(innovation < weights)  # the innovation gate decides on this run (the VAN: its physics knows it)
    weights = np.minimum(weights, innovation)
    np.testing.assert_allclose(r.estimate[r.valid], blend_residual(physics, residual, limits, weights), atol=1e-9)
    # wire and slot carry that estimate
    wire = r.wire[r.valid]
    assert np.all(wire[:, 2] == 1) and np.max(np.abs(wire[:, :2] - r.estimate[r.valid])) <= DBC_STEP / 2 + 1e-9
    np.testing.assert_allclose(r.slot[r.valid][:, :2], r.estimate[r.valid], atol=1e-7)
    # live: the closed-loop physics holds the yaw rate to a tenth of the truth's RMS (no drift), and the
    # hybrid stays far from answering zero (on this lane change it is worse than its physics: models/README.md)
    m = r.metrics
    truth_rms = float(np.sqrt(np.mean(r.truth[r.valid, 1] ** 2)))
    assert m["yaw_rate"]["physics_rmse"] < 0.1 * truth_rms, m
    assert m["yaw_rate"]["hybrid_rmse"] < 0.25 * truth_rms, m
    assert m["sideslip"]["hybrid_rmse"] < 0.004, m
    assert r.loop.overruns == 0


def test_frame_loss_invalidates_reinitialises_physics_and_refills_the_window(model, can_root, recording):
    from hil_sim.faults import Fault, FaultSchedule
    from hil_sim.rigs.hybrid import run_hybrid_sim

    recorder = recording(model)
    window = model.inputs[0].shape[1]
    faults = FaultSchedule([Fault("can_frame_loss", onset_s=2.0, duration_s=0.3, target="HYBRID_IMU", magnitude=1.0)])
    r = run_hybrid_sim(recorder, "iso_dlc_90kmh", can_root=can_root, faults=faults, seed=3, duration_s=3.5)
    t = np.round(r.t_s, 6)
    # the IMU frame of 1.99 s is older than 2.5 periods (25 ms) from 2.02 s on; frames return at 2.30 s
    stale = (t >= 2.02) & (t < 2.3)
    assert all(reason.startswith("stale input ax_mps2") for reason in np.array(r.reasons, dtype=object)[stale])
    assert np.isnan(r.physics[stale]).all()  # the physical models did not run on stale inputs either
    refill = (t >= 2.3) & (t < 2.3 + (window - 1) * DT - 1e-9)
    assert all(reason.startswith("window filling") for reason in np.array(r.reasons, dtype=object)[refill])
    assert not r.valid[stale | refill].any() and r.valid[t >= 2.3 + (window - 1) * DT - 1e-9].all()
    assert r.physics_resets == 2
    # the model never saw a stale row: it ran exactly on the valid cycles, each window all finite
    assert len(recorder.calls) == int(r.valid.sum()) and all(np.isfinite(c).all() for c in recorder.calls)
    # the first window after the outage holds only rows from after it
    first_after = int(np.flatnonzero(r.valid & (t >= 2.3))[0])
    call_index = int(r.valid[:first_after + 1].sum()) - 1
    np.testing.assert_allclose(recorder.calls[call_index][0][:, 0], r.physics[first_after - window + 1:first_after + 1, 0],
                               atol=1e-6)
    # wire: held estimate flagged invalid; slot NaN and valid 0
    before = int(np.flatnonzero(t == 2.01)[0])
    held = r.wire[stale]
    assert np.all(held[:, 2] == 0) and np.max(np.abs(held[:, :2] - r.estimate[before])) <= DBC_STEP / 2 + 1e-9
    assert np.isnan(r.slot[stale][:, :4]).all() and np.all(r.slot[stale][:, 4] == 0.0)
    assert r.app_stats["recoveries"] == 1


def test_nan_sensor_is_never_fed_to_the_model_and_physics_restarts(model, recording, nan_source):
    from edge.drivers.can_source import CanSource
    from hil_sim.clock import SimClock

    clock = SimClock()
    recorder = recording(model)
    window = model.inputs[0].shape[1]
    with (_steady_turn_ecu(clock, "hybrid-nan") as ecu,
          HybridEstimator(recorder, nan_source(CanSource(ecu.app_bus, ecu.db, ecu.mapping, clock=clock,
                                                         stale_after_s=0.025), "ay_mps2"), clock=clock) as app):
        results = _can_app.step_with_nan(app, app.source, clock, DT, 80, range(30, 40))
        valid = np.array([e.valid for e in results])
        nan_cycles = [e for e in results[30:40]]
        assert all(e.reason.startswith("non-finite input ay_mps2") for e in nan_cycles)
        assert all(math.isnan(e.sideslip_pm_rad) for e in nan_cycles)       # physics did not step on NaN
        assert not valid[30:40 + window - 1].any() and valid[40 + window - 1:].all()
        assert app.physics_resets == 2
        assert len(recorder.calls) == int(valid.sum()) and all(np.isfinite(c).all() for c in recorder.calls)
        # re-initialised in the steady state of the current inputs: a steady turn's a_y / v
        restart = results[40]
        gain = app.physics.constants.ay_sensor_gain
        assert abs(restart.yaw_rate_pm_rads - 2.0 / gain / 20.0) < 0.01


def test_out_of_envelope_window_publishes_the_physics_alone_flagged_invalid_and_counted(model, recording):
    """A roll-rate oscillation of ±1 rad/s (tens of σ of the training windows) in a steady turn: the
    network is not run on those windows, HYBRID_ESTIMATE carries the physics alone with EstimateValid 0,
    the slot NaN with the physics fields, the count is in the stats; the turn before it is valid."""
    from edge.drivers.can_source import CanSource
    from hil_sim.clock import SimClock

    clock = SimClock()
    recorder = recording(model)
    shaking = (0.5, 1.0)

    def roll_rate(t):
        return 1.0 * (-1) ** round(t / DT) if shaking[0] <= t < shaking[1] else 0.0

    with (_steady_turn_ecu(clock, "hybrid-envelope", roll_rate) as ecu,
          can.Bus(interface="virtual", channel="hybrid-envelope") as listener,
          HybridEstimator(recorder, CanSource(ecu.app_bus, ecu.db, ecu.mapping, clock=clock, stale_after_s=0.025),
                          clock=clock) as app):
        assert app.envelope is not None
        frame_id = ecu.db.get_message_by_name("HYBRID_ESTIMATE").frame_id
        results, wire = [], []
        for k in range(150):
            clock.advance_to(k * DT)
            calls = len(recorder.calls)
            results.append(app.step())
            sent = [ecu.db.decode_message(f.arbitration_id, f.data, decode_choices=False)
                    for f in iter(lambda: listener.recv(timeout=0), None) if f.arbitration_id == frame_id]
            assert len(sent) == 1
            wire.append((sent[0]["SideslipAngle"], sent[0]["YawRate"], sent[0]["EstimateValid"], len(recorder.calls) - calls))
        wire = np.array(wire)
        t = np.arange(150) * DT
        out = np.array([e.reason.startswith("input window outside the training envelope") for e in results])
        hot = (t >= shaking[0] + 0.05) & (t < shaking[1])
        assert out[hot].all() and not any(e.valid for e, h in zip(results, hot, strict=True) if h)
        assert np.all(wire[hot, 2] == 0) and np.all(wire[hot, 3] == 0)        # flagged; the network not run
        pm = np.array([(e.sideslip_pm_rad, e.yaw_rate_pm_rads) for e in results])
        assert np.max(np.abs(wire[hot, :2] - pm[hot])) <= DBC_STEP / 2 + 1e-9   # the physics alone on the wire
        assert app.stats.out_of_envelope == int(out.sum()) and app.stats.reasons["out of envelope"] == int(out.sum())
        steady = (t >= 0.3) & (t < shaking[0])
        assert all(e.valid for e, s in zip(results, steady, strict=True) if s) and np.all(wire[steady, 2] == 1)


def test_bus_off_flags_invalid_and_recovers(model, can_root):
    from hil_sim.faults import Fault, FaultSchedule
    from hil_sim.rigs.hybrid import run_hybrid_sim

    faults = FaultSchedule([Fault("bus_off", onset_s=1.0, duration_s=0.3, target="van_ecu")])
    r = run_hybrid_sim(model, "iso_dlc_90kmh", can_root=can_root, faults=faults, seed=3, duration_s=2.0)
    t = np.round(r.t_s, 6)
    during = (t >= 1.05) & (t < 1.3)
    assert not r.valid[during].any() and r.valid[-1]
    assert r.can_stats["source"]["bus_off_events"] == 1 and not r.can_stats["bus_off"]


def test_app_refuses_a_mapping_without_the_physics_inputs(model):
    from hil_sim.devices.can_node import load_vehicle_db, vehicle_mapping

    full = vehicle_mapping("hybrid")
    with _can_app.silent_bus("hybrid-refuse") as bus:
        _can_app.assert_refuses_mappings_lacking(HybridEstimator, model, bus, full, feature="road_wheel_angle_rad")
        with open_hybrid_estimator(model, bus, full, db=load_vehicle_db()) as app:
            _can_app.assert_waits_for_the_first_frame(app, SLOT_FIELDS, 100.0, "sideslip_rad")


def test_edge_run_hybrid_sim_command(sim_command, capsys):
    from edge.cli import main

    summary = sim_command("hybrid", BUNDLE, "--duration", "1.5")
    assert summary["cycles"] == 150 and summary["valid_cycles"] == 150 - 20
    m = summary["metrics_over_valid_cycles"]
    assert m["yaw_rate"]["hybrid_rmse"] < m["yaw_rate"]["physics_rmse"]
    # --precision reaches any artifact of the bundle: FP32 TFLite, the accurate one for this LSTM
    assert main(["run", "hybrid", BUNDLE, "--sim", "--duration", "1.5", "--backend", "tflite", "--precision", "fp32",
                 "--json"]) == 0
    fp32 = json.loads(capsys.readouterr().out)
    assert (fp32["backend"], fp32["artifact"]) == ("tflite", "model_fp32.tflite")


@pytest.mark.slow
def test_tiny_recipe_builds_a_bundle_the_app_runs(tmp_path, can_root):
    from export.recipes.hybrid_estimator import RecipeConfig, build
    from hil_sim.rigs.hybrid import run_hybrid_sim

    out = tmp_path / "tiny.edgebundle"
    result = build(RecipeConfig.tiny(), out)
    ev = result.manifest["training"]["evaluation"]["runs"]["iso_dlc_90kmh"]["with_sensor_noise"]
    assert set(ev) == {"sideslip", "yaw_rate"} and ev["yaw_rate"]["physics"] > 0
    r = run_hybrid_sim(str(out), can_root=can_root, duration_s=1.0, backend="onnx")
    # every cycle after the window filled ran the network or was held out of the tiny model's narrow envelope
    assert r.valid.sum() + r.app_stats["out_of_envelope"] == 100 - 8  # 64 calibration windows: a tight envelope


@pytest.mark.slow
def test_hot_reload_from_a_flash_target_swaps_between_cycles_and_restarts_physics_for_new_constants(tmp_path):
    """`edge run hybrid DIR`: v2 (same vehicle) takes over without an invalid cycle; v3 (another
    vehicle mass) takes over too, and the physics restart with its constants while the window refills."""
    pytest.importorskip("ai_edge_litert")
    from edge.deploy.flash import flash
    from hil_sim.clock import SimClock
    from tests.model_factory import reversioned_bundle, wait_until_settled

    target = tmp_path / "van-ecu"
    flash(BUNDLE, target)
    v2 = reversioned_bundle(BUNDLE, tmp_path / "hybrid_v2.edgebundle", "9.9.8")
    mass = json.loads(_manifest_text(BUNDLE))["training"]["physics"]["vehicle"]["mass_kg"]

    def heavier(manifest):
        manifest["training"]["physics"]["vehicle"]["mass_kg"] = 1.2 * mass

    v3 = reversioned_bundle(BUNDLE, tmp_path / "hybrid_v3.edgebundle", "9.9.9", edit=heavier)
    clock = SimClock()
    with (_steady_turn_ecu(clock, "hybrid-reload") as ecu,
          open_hybrid_estimator(str(target), ecu.app_bus, ecu.mapping, db=ecu.db, clock=clock, backend="tflite",
                                reload_options={"poll_interval_s": 0.05, "warmup_calls": 3}) as app):
        assert app.reloader is not None and app.physics.constants.mass_kg == mass
        results, versions = [], []
        for k in range(160):
            if k == 40:
                flash(v2, target)
            if k == 100:
                flash(v3, target)
            clock.advance_to(k * DT)
            results.append(app.step())
            versions.append(app.reloader.version)
            if app.reloader.state == "loading":
                wait_until_settled(app.reloader)  # the simulated clock stands still: the swap lands next cycle
        valid = np.array([e.valid for e in results])
        window = app.window
        swaps = [k for k in range(1, len(versions)) if versions[k] != versions[k - 1]]
        assert len(swaps) == 2 and "9.9.8" in versions[swaps[0]] and "9.9.9" in versions[swaps[1]], sorted(set(versions))
        assert 40 <= swaps[0] < 50 and 100 <= swaps[1] < 110
        assert app.stats.model_swaps == 2
        first_valid = int(np.argmax(valid))
        assert valid[first_valid:swaps[1]].all()          # same vehicle: the swap cost no estimate
        # another vehicle: the physics restarted at the swap cycle and the window refilled
        assert app.physics_resets == 2 and app.physics.constants.mass_kg == pytest.approx(1.2 * mass)
        assert results[swaps[1]].reason == f"window filling (1/{window} rows)"
        assert not valid[swaps[1]:swaps[1] + window - 1].any() and valid[swaps[1] + window - 1:].all()


def _steady_turn_ecu(clock, channel: str, roll_rate=lambda t: 0.0, ay_mps2: float = 2.0):
    """The van's ECU (:class:`~hil_sim.rigs.hybrid.HybridRig`'s frames) sending a steady ``ay_mps2``
    turn at 20 m/s and δ = 0.01 rad (``roll_rate(t)`` rad/s), and the app's bus, on a python-can
    ``virtual`` channel."""
    from hil_sim.rigs.hybrid import HybridRig

    signals = {"ax_mps2": 0.1, "ay_mps2": ay_mps2, "road_wheel_angle_rad": 0.01, "vx_mps": 20.0}
    return _can_app.virtual_ecu("hybrid", lambda t: {**signals, "roll_rate_rads": roll_rate(t)}, clock,
                                HybridRig.messages, channel=channel, node_name="van_ecu")


def _manifest_text(bundle) -> str:
    import tarfile

    with tarfile.open(bundle) as tar:
        return tar.extractfile("manifest.json").read().decode()


# ---- the confidence gate (ConsistencyGate) ----------------------------------------------------------------


def _turn(seconds: float = 4.0, seed: int = 0) -> dict[str, np.ndarray]:
    """A consistent sine-steer-like truth: r(t), β(t) and a_y = v (β̇ + r), with IMU-like noise on a_y."""
    t = np.arange(0.0, seconds, DT)
    v = np.full_like(t, 20.0)
    r = 0.25 * np.sin(2 * math.pi * 0.5 * t)
    beta = -0.01 * np.sin(2 * math.pi * 0.5 * t - 0.3)
    ay = v * (np.gradient(beta, DT) + r) + np.random.default_rng(seed).normal(0.0, 0.05, t.shape)
    return {"v": v, "r": r, "beta": beta, "ay": ay}


def _gate_run(physics: np.ndarray, corrected: np.ndarray, turn: dict[str, np.ndarray]) -> np.ndarray:
    from edge.apps.hybrid_estimator import ConsistencyGate

    gate = ConsistencyGate(DT)
    return np.array([gate.step(*physics[i], *corrected[i], turn["ay"][i], turn["v"][i]) for i in range(len(physics))])


def test_gate_shrinks_a_correction_that_breaks_the_kinematic_consistency():
    turn = _turn()
    truth = np.stack([turn["beta"], turn["r"]], axis=1)
    # the correction adds a wrong yaw-rate offset and a sideslip swing a_y does not support (a constant sideslip
    # offset is beyond any kinematic check: a_y sees β̇, not β)
    wrong_swing = 0.02 * np.sin(2 * math.pi * 0.5 * np.arange(len(truth)) * DT)
    corrected = truth + np.stack([wrong_swing, np.full(len(truth), 0.06)], axis=1)
    w = _gate_run(truth, corrected, turn)
    assert np.all((w >= 0) & (w <= 1))
    assert np.all(w[-100:] < 0.05)          # the last second: both corrections shrunk to (nearly) nothing


def test_gate_keeps_a_correction_that_restores_the_consistency():
    turn = _turn()
    truth = np.stack([turn["beta"], turn["r"]], axis=1)
    # the physics is off in one quantity (its sideslip scaled down, or its yaw rate lagging, as on a vehicle it
    # has no constants of); the corrected one is the truth. Each weight judges its quantity with the other's physics.
    beta_off = np.stack([0.4 * turn["beta"], turn["r"]], axis=1)
    assert np.all(_gate_run(beta_off, truth, turn)[-300:, 0] > 0.95)
    yaw_off = np.stack([turn["beta"], 0.8 * np.roll(turn["r"], 15)], axis=1)
    assert np.all(_gate_run(yaw_off, truth, turn)[-300:, 1] > 0.95)


def test_gate_is_smooth_and_forgets_on_reset():
    from edge.apps.hybrid_estimator import ConsistencyGate

    turn = _turn()
    truth = np.stack([turn["beta"], turn["r"]], axis=1)
    ramp = np.linspace(0.0, 0.06, len(truth))          # a yaw-rate correction error growing slowly
    w = _gate_run(truth, truth + np.stack([np.zeros_like(ramp), ramp], axis=1), turn)[:, 1]
    assert w[10] > 0.9 and w[-1] < 0.05
    assert np.max(np.abs(np.diff(w))) < 0.1           # no jumps: the weight moves over many cycles
    assert np.any((w > 0.2) & (w < 0.8))
    gate = ConsistencyGate(DT)
    for i in range(len(truth)):
        gate.step(*truth[i], truth[i, 0], truth[i, 1] + 0.06, turn["ay"][i], turn["v"][i])
    assert gate.step(*truth[0], truth[0, 0], truth[0, 1] + 0.06, turn["ay"][0], turn["v"][0])[1] < 0.05
    fresh = ConsistencyGate(DT).step(*truth[0], truth[0, 0], truth[0, 1] + 0.06, turn["ay"][0], turn["v"][0])
    assert fresh[1] > 0.9
    gate.reset()
    assert gate.step(*truth[0], truth[0, 0], truth[0, 1] + 0.06, turn["ay"][0], turn["v"][0]) == fresh
    with pytest.raises(EdgeValueError):
        ConsistencyGate(DT, ratio_full=2.0, ratio_none=1.0)


# ---- the innovation gate (InnovationGate) -----------------------------------------------------------------


def _nis_mean_on_sine_steer(truth: VehicleConstants) -> np.ndarray:
    """The innovation gate's averaged NIS of an observer told ``CAR`` while ``truth`` (a linear single-track
    vehicle) drives a 0.5 Hz sine steer (0.03 rad road wheel) at 20 m/s; a_y with its IMU gain and noise."""
    from edge.apps.hybrid_estimator import InnovationGate

    t = np.arange(0.0, 6.0, DT)
    steer, v = 0.03 * np.sin(2 * math.pi * 0.5 * t), 20.0
    plant = SingleTrackModel(truth, DT)
    plant.reset(0.0, v)
    states = np.array([plant.step(d, v) for d in steer])
    ay = v * (np.gradient(states[:, 0], DT) + states[:, 1]) * truth.ay_sensor_gain
    ay = ay + np.random.default_rng(0).normal(0.0, 0.05, len(t))
    physics, gate, means = VehiclePhysics(CAR, DT), InnovationGate(DT), []
    physics.reset(0.0, v, 0.0)
    for d, a in zip(steer, ay, strict=True):
        physics.step(d, v, a)
        gate.update(physics.nis)
        means.append(gate.nis_mean)
    return np.array(means)


def test_observer_nis_is_small_on_its_own_vehicle_and_large_on_half_the_cornering_stiffness():
    import dataclasses

    from edge.apps.hybrid_estimator import InnovationGate

    nominal = _nis_mean_on_sine_steer(CAR)[-300:]
    soft = _nis_mean_on_sine_steer(dataclasses.replace(CAR, cornering_front_n_per_rad=40_000.0,
                                                       cornering_rear_n_per_rad=45_000.0))[-300:]
    assert np.mean(soft) > 1.8 * np.mean(nominal)
    # what the gate makes of it (the app's constants): the sideslip correction nearly off on the vehicle the
    # physics knows, about half on one with half its tyres' stiffness
    gate = InnovationGate(DT)
    w_nominal = np.array([gate.weights_at(m) for m in nominal])
    w_soft = np.array([gate.weights_at(m) for m in soft])
    assert np.mean(w_nominal[:, 0]) < 0.1 < 0.3 < np.mean(w_soft[:, 0])
    assert np.mean(w_soft[:, 1]) > np.mean(w_nominal[:, 1])


def test_innovation_gate_weights_average_and_restart():
    from edge.apps.hybrid_estimator import InnovationGate

    gate = InnovationGate(DT, time_constant_s=0.5, sideslip_nis=(0.1, 0.3), yaw_rate_nis=(0.0, 1.0))
    assert gate.weights() == (0.0, 0.0) and math.isnan(gate.nis_mean)     # nothing averaged yet: the physics alone
    gate.update(0.2)
    assert gate.nis_mean == pytest.approx(0.2)                             # normalised: no bias towards 0 at the start
    assert gate.weights() == pytest.approx((0.5, 0.2 ** 2 * (3 - 0.4)))    # smoothstep inside each range
    for _ in range(400):
        gate.update(5.0)
    assert gate.nis_mean == pytest.approx(5.0, rel=1e-3) and gate.weights() == (1.0, 1.0)
    assert gate.weights_at(0.05) == (0.0, pytest.approx(0.05 ** 2 * (3 - 0.1)))
    gate.update(math.nan)                                                  # the observer restarted
    assert math.isnan(gate.nis_mean) and gate.weights() == (0.0, 0.0)
    with pytest.raises(EdgeValueError):
        InnovationGate(DT, sideslip_nis=(0.3, 0.1))


def test_app_publishes_the_physics_alone_while_the_innovation_is_small():
    """A steady turn the bundle's own single-track constants explain (a_y = gain · v · r_ss at δ, v): the
    observer's NIS falls to nothing, the gate's weights to 0, and the app publishes its physics alone
    (the consistency gate alone would keep about 0.93 of the correction here)."""
    pytest.importorskip("ai_edge_litert")
    from hil_sim.clock import SimClock

    constants = VehicleConstants.from_dict(json.loads(_manifest_text(BUNDLE))["training"]["physics"]["vehicle"])
    ay_mps2 = 20.0 * constants.steady_state(0.01, 20.0)[1] * constants.ay_sensor_gain
    clock = SimClock()
    with (_steady_turn_ecu(clock, "hybrid-innovation", ay_mps2=ay_mps2) as ecu,
          open_hybrid_estimator(BUNDLE, ecu.app_bus, ecu.mapping, db=ecu.db, clock=clock, backend="tflite") as app):
        results = []
        for k in range(400):
            clock.advance_to(k * DT)
            results.append(app.step())
        last = results[-1]
        assert all(e.valid for e in results[-200:])
        assert app.innovation_gate.nis_mean < 1e-3
        assert max(app.gate_weights) < 1e-9       # the yaw rate's NIS range starts at 0: only nearly 0
        assert last.sideslip_rad == pytest.approx(last.sideslip_pm_rad, rel=0, abs=1e-12)
        assert last.yaw_rate_rads == pytest.approx(last.yaw_rate_pm_rads, rel=0, abs=1e-12)
