"""The van estimator: the shipped bundle on a freshly simulated held-out manoeuvre, the app in
lockstep HIL over edge_sim against the model run offline, and its failsafe under CAN faults."""

from __future__ import annotations

import os

import numpy as np
import pytest

pytest.importorskip("can")
pytest.importorskip("cantools")

import edge.runtime  # noqa: E402
from edge.apps.brake_features import WindowFeatures  # noqa: E402
from edge.apps.van_estimator import SLOT_FIELDS, VanEstimator, open_van_estimator  # noqa: E402
from edge.apps.vehicle_baselines import KF_HOLDS_BELOW_NIS  # noqa: E402
from hil_sim.faults import Fault, FaultSchedule  # noqa: E402
from tests.apps import _can_app  # noqa: E402
from tests.model_factory import reversioned_bundle, wait_until_settled  # noqa: E402

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
BUNDLE = os.path.join(REPO, "models", "roll_sideslip.edgebundle")
FEATURES = ["ax_mps2", "ay_mps2", "roll_rate_rads", "yaw_rate_rads", "road_wheel_angle_rad", "vx_mps"]
HELD_OUT = "jturn_left_75kmh_75deg_mu0.7"  # 6 s: the shortest held-out manoeuvre
DBC_STEP_RAD = 1e-4  # VAN_ESTIMATE's RollAngle / SideslipAngle resolution
WARM_UP = 25  # the shipped model's longest running window (samples): estimates start on the 25th good one

# Bounds on a fresh noise draw of the held-out J-turn, INT8 TFLite through edge.runtime. The shipped
# bundle (2.1.0) measured roll 0.055 deg / sideslip 0.192 deg here (models/README.md); the bounds leave room for
# another noise draw, and a model that learnt nothing (the tiny recipe's: > 1 deg) fails them.
ROLL_RMSE_BOUND_DEG = 0.12
SIDESLIP_RMSE_BOUND_DEG = 0.35


def _device_rows(model, data):
    """(rows, ready, base) as the device computes them over one recorded run ``data``: the six signals,
    the baselines of edge.apps.vehicle_baselines the bundle names (stepped from a fresh state), their
    windows; ``base`` (N, 2) what the model's residual outputs add to (zeros for estimate outputs)."""
    from edge.apps.van_estimator import baselines_of, baselines_record
    from edge.apps.vehicle_baselines import BASELINE_SIGNALS, baselines_over_runs

    names = list(model.inputs[0].feature_names)
    raw = np.stack([data[f] for f in FEATURES], axis=1)
    feats = WindowFeatures.from_names(names, batch=1)
    if len(feats.signals) > len(FEATURES):
        b = baselines_of(model)
        base = baselines_over_runs(b.constants, b.dt_s, np.zeros(len(raw), int), data)
        derived = np.stack([base["roll"]["roll_gradient"], base["sideslip"]["kinematic"],
                            base["sideslip"]["single_track_kf"]], axis=1)
        raw = np.concatenate([raw, derived], axis=1)
    rows, ready = feats.compute(raw[None])
    residual_of = (baselines_record(model) or {}).get("residual_of")
    adds = np.zeros((len(raw), 2))
    if residual_of:
        adds = raw[:, [len(FEATURES) + BASELINE_SIGNALS.index(residual_of[o]) for o in ("roll_rad", "sideslip_rad")]]
    return rows[0], ready[0], adds


def test_app_module_imports_only_numpy_and_stdlib(heavy_imports):
    assert heavy_imports("edge.apps.van_estimator") == []


def test_shipped_bundle_meets_bound_on_a_fresh_held_out_manoeuvre(model):
    from hil_sim.plants.vehicle import VAN
    from hil_sim.scenarios.van import add_sensor_noise, angle_error_metrics, evaluation_manoeuvres, seed000_dataset

    manifest = model.manifest.raw
    names = manifest["inputs"][0]["feature_names"]
    assert names[:6] == FEATURES and len(names) == 6 + 4 * 2 * 2  # + mean/std over 10 and 25 samples of 4 signals
    assert manifest["rate_hz"] == 50
    trained_on = manifest["training"]["evaluation"]["manoeuvres"]
    assert HELD_OUT in trained_on  # a held-out run of the recipe, never in the training grid
    clean = seed000_dataset(evaluation_manoeuvres(VAN, [HELD_OUT]).values(), 50.0, stable_only=False)
    data = add_sensor_noise(clean, seed=98765)  # a noise draw the recipe never used
    rows, ready, adds = _device_rows(model, data)  # the device's computation
    assert int(ready.sum()) == len(rows) - (WARM_UP - 1)
    x = rows[ready].astype(np.float32)
    y = np.stack([data["true_roll_rad"], data["true_sideslip_rad"]], axis=1)[ready]
    pred = np.array([np.array(model(x[i:i + 1]))[0] for i in range(len(x))]) + adds[ready]
    m = angle_error_metrics(pred, y)
    assert m["roll"]["rmse_deg"] < ROLL_RMSE_BOUND_DEG, m
    assert m["sideslip"]["rmse_deg"] < SIDESLIP_RMSE_BOUND_DEG, m


def test_lockstep_hil_estimates_match_the_model_run_offline_on_the_decoded_features(model, can_root):
    from hil_sim.rigs.van import run_van_sim

    r = run_van_sim(model, HELD_OUT, can_root=can_root, seed=3)
    # no frame before the first cycle, then the windows fill: the 25th good sample gives the first estimate
    assert len(r.t_s) == 300 and r.valid[WARM_UP:].all() and not r.valid[:WARM_UP].any()
    assert r.reasons[0].startswith("no frame yet")
    assert all(reason.startswith("warming up") for reason in r.reasons[1:WARM_UP])
    # The windows (and baselines) the app computed are the recipe's computation over the signals it
    # decoded off the bus.
    rows, ready, adds = _device_rows(model, dict(zip(FEATURES, r.features[1:].T, strict=True)))
    np.testing.assert_allclose(r.model_inputs[1:][ready], rows[ready], rtol=1e-6, atol=1e-6)
    # The same artifact loaded afresh, fed the rows the app fed its model; the sideslip is the network's
    # or, where the app says so (the fallback), the Kalman filter's stepped over the same decoded signals.
    offline = edge.runtime.load(BUNDLE, artifact=r.artifact, num_threads=1)
    x = r.model_inputs[r.valid].astype(np.float32)
    again = np.array([np.array(offline(x[i:i + 1]))[0] for i in range(len(x))]) + adds[r.valid[1:]]
    source = r.sideslip_source[r.valid]
    kf = {k: v[r.valid[1:]] for k, v in _kf_over(model, r.features[1:]).items()}
    again[:, 1] = np.where(source == 1, kf["sideslip"], again[:, 1])
    np.testing.assert_allclose(r.estimate[r.valid], again, rtol=0, atol=1e-7)
    np.testing.assert_array_equal(source, kf["nis_mean"] < KF_HOLDS_BELOW_NIS)
    # What went on the wire (decoded by the ECU) and into the slot is that estimate, and its source.
    wire = r.wire[r.valid]
    assert np.all(wire[:, 2] == 1)  # valid, whichever the source
    assert np.max(np.abs(wire[:, :2] - r.estimate[r.valid])) <= DBC_STEP_RAD / 2 + 1e-9
    np.testing.assert_array_equal(wire[:, 3], source)
    np.testing.assert_allclose(r.slot[r.valid][:, :2], r.estimate[r.valid], atol=1e-7)
    np.testing.assert_array_equal(r.slot[r.valid][:, 2], source)
    assert np.all(r.slot[r.valid][:, 3] == 1.0)
    assert r.app_stats["sideslip_from_baseline"] == int(source.sum())
    # Live accuracy against the plant's truth within the offline bound.
    assert r.metrics["roll"]["rmse_deg"] < ROLL_RMSE_BOUND_DEG
    assert r.metrics["sideslip"]["rmse_deg"] < SIDESLIP_RMSE_BOUND_DEG
    assert r.app_stats["estimates"] == int(r.valid.sum()) and r.loop.overruns == 0


def _kf_over(model, features):
    """The bundle's Kalman filter over one run of decoded signals (N, 6): sideslip and averaged NIS."""
    from edge.apps.van_estimator import baselines_of
    from edge.apps.vehicle_baselines import baselines_over_runs

    b = baselines_of(model)
    base = baselines_over_runs(b.constants, b.dt_s, np.zeros(len(features), int), dict(zip(FEATURES, features.T, strict=True)))
    return {"sideslip": base["sideslip"]["single_track_kf"], "nis_mean": base["kf_nis"]["nis_mean"]}


def test_the_sideslip_falls_back_to_the_kalman_filter_where_its_innovations_are_small_and_says_so(model, can_root):
    """Straight on, the linear nominal model explains the van (the filter's sideslip, source 1); in the
    J-turn's saturated tyres it does not (the network's, source 0): both on one run, named on the wire,
    in the slot and counted; ``sideslip_fallback=False`` keeps the network throughout."""
    from hil_sim.rigs.van import run_van_sim

    r = run_van_sim(model, HELD_OUT, can_root=can_root, seed=3)
    valid = r.valid
    source = r.sideslip_source[valid]
    assert source.min() == 0 and source.max() == 1
    t_step = r.t_s[valid][source == 0].min()  # the network takes over once the van turns in
    assert (source[r.t_s[valid] < t_step] == 1).all() and r.t_s[valid][0] < t_step
    assert r.app_stats["sideslip_from_baseline"] == int(source.sum()) > 0
    np.testing.assert_array_equal(r.wire[valid][:, 3], source)
    off = run_van_sim(model, HELD_OUT, can_root=can_root, seed=3, sideslip_fallback=False)
    assert (off.sideslip_source[off.valid] == 0).all() and (off.wire[off.valid][:, 3] == 0).all()
    assert off.app_stats["sideslip_from_baseline"] == 0
    network_only = np.abs(off.estimate[valid][:, 1] - r.estimate[valid][:, 1]) > 1e-9
    np.testing.assert_array_equal(network_only, source == 1)  # the two runs differ exactly where the source does


def test_frame_loss_flags_the_estimate_invalid_holds_it_and_recovers(model, can_root, recording):
    from hil_sim.rigs.van import run_van_sim

    recorder = recording(model)
    faults = FaultSchedule([Fault("can_frame_loss", onset_s=2.0, duration_s=0.5, target="VAN_IMU", magnitude=1.0)])
    r = run_van_sim(recorder, HELD_OUT, can_root=can_root, faults=faults, seed=3)
    t = np.round(r.t_s, 6)
    # Inputs are stale after 2.5 periods (50 ms): the IMU frame of 1.98 s is too old from 2.04 s on.
    lost = (t >= 2.04) & (t < 2.5)
    # the windows restart after the gap (none spans it): estimates resume on the 25th good sample
    refill = (t >= 2.5) & (t < 2.5 + (WARM_UP - 1) * 0.02 - 1e-9)
    warm = (t > 0) & (t < (WARM_UP - 0.5) * 0.02)
    assert not r.valid[lost | refill].any() and r.valid[~(lost | refill | warm) & (t > 0)].all()
    reasons = np.array(r.reasons, dtype=object)
    assert all(reason.startswith("stale input ax_mps2") for reason in reasons[lost])
    assert all(reason.startswith("warming up") for reason in reasons[refill])
    # The model never saw a stale or non-finite input: it ran exactly on the valid cycles.
    assert len(recorder.calls) == int(r.valid.sum())
    assert all(np.isfinite(c).all() for c in recorder.calls)
    # On the wire: the last valid estimate held, flagged invalid; the slot carries NaN, valid 0.
    before = np.flatnonzero(t == 2.02)[0]
    held = r.wire[lost]
    assert np.all(held[:, 2] == 0)
    assert np.max(np.abs(held[:, :2] - r.estimate[before])) <= DBC_STEP_RAD / 2 + 1e-9
    assert np.isnan(r.slot[lost][:, :3]).all() and np.all(r.slot[lost][:, 3] == 0.0)  # roll, sideslip, source: NaN
    # And back: once the windows are full again the estimate is valid.
    after = np.flatnonzero(t == round(2.5 + (WARM_UP - 1) * 0.02, 6))[0]
    assert r.valid[after] and not r.valid[after - 1] and r.wire[after, 2] == 1 and np.isfinite(r.slot[after]).all()
    s = r.app_stats
    assert s["recoveries"] == 1 and s["invalid_events"] == 2  # the wait for the first frame, and the loss
    assert s["reasons"]["stale input"] == int(lost.sum())
    # Only the lost frames' signals went stale; the chassis message kept arriving.
    assert r.can_stats["ecu_lost"] == 25


def test_bus_off_holds_sends_flags_invalid_and_recovers(model, can_root):
    from hil_sim.rigs.van import run_van_sim

    faults = FaultSchedule([Fault("bus_off", onset_s=1.5, duration_s=0.4, target="van_ecu")])
    r = run_van_sim(model, HELD_OUT, can_root=can_root, faults=faults, seed=3, duration_s=3.0)
    t = np.round(r.t_s, 6)
    during = (t >= 1.54) & (t < 1.9)
    assert not r.valid[during].any() and r.valid[t >= 1.92 + (WARM_UP - 1) * 0.02 - 1e-9].all()
    assert np.isnan(r.wire[during][:, 0]).all()  # the controller is bus-off: nothing reaches the wire
    assert r.app_stats["publish_failures"] > 0 and r.can_stats["source"]["bus_off_events"] == 1
    assert r.can_stats["source"]["recoveries"] == 1 and not r.can_stats["bus_off"]


def test_app_refuses_a_mapping_without_the_models_features(model):
    from hil_sim.devices.can_node import load_vehicle_db, vehicle_mapping

    full = vehicle_mapping("van")
    with _can_app.silent_bus("van-refuse") as bus:
        _can_app.assert_refuses_mappings_lacking(VanEstimator, model, bus, full, feature="yaw_rate_rads",
                                                 output="estimate_valid")
        with open_van_estimator(model, bus, full, db=load_vehicle_db()) as app:
            _can_app.assert_waits_for_the_first_frame(app, SLOT_FIELDS, 50.0, "roll_rad")


def test_edge_van_sim_command(sim_command):
    summary = sim_command("van", BUNDLE, "--manoeuvre", HELD_OUT, "--duration", "2")
    assert summary["cycles"] == 100 and summary["valid_cycles"] == 100 - WARM_UP
    assert summary["metrics_over_valid_cycles"]["roll"]["rmse_deg"] < ROLL_RMSE_BOUND_DEG


@pytest.mark.slow
def test_a_model_flashed_mid_run_takes_over_between_cycles_and_a_wrong_one_is_refused(tmp_path, can_root):
    """`edge run van DIR` on a flash target: v2 flashed at 2 s takes over without one invalid cycle;
    the camera CNN flashed at 4 s (another interface) is refused and v2 keeps running."""
    pytest.importorskip("ai_edge_litert")
    from edge.deploy.flash import flash
    from hil_sim.rigs.van import run_van_sim

    target = tmp_path / "van-ecu"
    flash(BUNDLE, target)
    v2 = reversioned_bundle(BUNDLE, tmp_path / "roll_sideslip_v2.edgebundle", "9.9.9")
    wrong = os.path.join(REPO, "models", "camera_angle_64.edgebundle")
    result = run_van_sim(str(target), HELD_OUT, backend="tflite", can_root=can_root,
                         reload_options={"poll_interval_s": 0.05, "warmup_calls": 3},
                         at=[(2.0, lambda app: flash(v2, target)), (2.5, lambda app: wait_until_settled(app.reloader)),
                             (4.0, lambda app: flash(wrong, target)), (4.5, lambda app: wait_until_settled(app.reloader))])
    versions = result.versions
    first, = {v for v in versions[:50]}
    assert "9.9.9" not in first
    swapped = [i for i in range(1, len(versions)) if versions[i] != versions[i - 1]]
    assert len(swapped) == 1 and "9.9.9" in versions[swapped[0]], sorted(set(versions))
    assert 2.0 <= result.t_s[swapped[0]] <= 2.6
    assert versions[-1] == versions[swapped[0]]  # the wrong model never ran
    assert result.app_stats["model_swaps"] == 1
    rejected = [e for e in result.reload_events if "rejected" in e]
    assert len(rejected) == 1 and "camera_angle" in rejected[0] and "interface" in rejected[0], result.reload_events
    # The swap cost no estimate: after the first valid cycle every cycle is valid, before and after.
    first_valid = int(np.argmax(result.valid))
    assert result.valid[first_valid:].all(), [r for r in result.reasons if r]
    assert result.metrics["roll"]["rmse_deg"] < ROLL_RMSE_BOUND_DEG


# ---- the training envelope (issue 16) ------------------------------------------------------------------

@pytest.fixture(scope="module")
def enveloped_bundle():
    """The shipped van bundle, which carries the envelope its export fitted (on its calibration rows,
    drawn from the training data), plus a fresh noisy replay of the held-out J-turn."""
    from hil_sim.plants.vehicle import VAN
    from hil_sim.scenarios.van import add_sensor_noise, evaluation_manoeuvres, seed000_dataset

    replay = add_sensor_noise(seed000_dataset(evaluation_manoeuvres(VAN, [HELD_OUT]).values(), 50.0,
                                              stable_only=False), seed=98765)
    return BUNDLE, replay


def test_a_21_sigma_roll_rate_window_is_flagged_out_of_envelope_on_the_wire_and_counted(enveloped_bundle, can_root):
    import can

    from edge.drivers.can_source import CanSource
    from hil_sim.clock import SimClock

    path, replay = enveloped_bundle
    model = edge.runtime.load(path, backend="tflite", num_threads=1)
    assert model.manifest.raw["inputs"][0]["envelope"]["kind"] == "mahalanobis"  # the export's, not the test's
    norm = model.inputs[0].normalisation
    names = list(model.inputs[0].feature_names)
    roll_window = [i for i, n in enumerate(names) if n.startswith("roll_rate_rads.")]
    injected = range(150, 200)
    clock = SimClock()

    def sensors(t_s):
        k = min(int(round(t_s * 50)), len(replay["t_s"]) - 1)
        values = {f: float(replay[f][k]) for f in FEATURES}
        if k in injected:  # a roll-rate oscillation of ±0.15 rad/s no vehicle of the training set shows
            values["roll_rate_rads"] += 0.15 * (-1) ** k
        return values

    with (_can_app.virtual_ecu("van", sensors, clock, ("VAN_IMU", "VAN_CHASSIS"), channel="van-envelope",
                               node_name="van_ecu") as ecu,
          can.Bus(interface="virtual", channel="van-envelope") as listener,
          VanEstimator(model, CanSource(ecu.app_bus, ecu.db, ecu.mapping, clock=clock, stale_after_s=0.05),
                       clock=clock) as app):
        assert app.envelope is not None
        results, wire, baselines = [], [], []
        for k in range(len(replay["t_s"])):
            clock.advance_to(k * 0.02)
            results.append(app.step())
            baselines.append(app._base_now)  # this cycle's (roll gradient, kinematic, Kalman filter)
            sent = []  # this cycle's VAN_ESTIMATE as a receiver decodes it off the bus
            while (frame := listener.recv(timeout=0)) is not None:
                if frame.arbitration_id == ecu.db.get_message_by_name("VAN_ESTIMATE").frame_id:
                    sent.append(ecu.db.decode_message(frame.arbitration_id, frame.data, decode_choices=False))
            assert len(sent) == 1
            wire.append((sent[0]["EstimateValid"], sent[0]["RollAngle"], sent[0]["SideslipAngle"]))
        valid = np.array([e.valid for e in results])
        flagged = np.array([e.reason.startswith("input window outside the training envelope") for e in results])
        z = [max(abs((e.model_input[i] - norm.offset[i]) / norm.scale[i]) for i in roll_window) for e in results]
        # the case of issue 16: the roll-rate window features at 21 sigma and more of the training normalisation
        hot = [k for k in injected if k >= injected.start + 10]  # the 10-sample window is full of the oscillation
        assert min(z[k] for k in hot) >= 21
        assert flagged[hot].all() and not valid[hot].any()
        assert all(int(wire[k][0]) == 0 for k in hot)  # the DBC's EstimateValid says so on the wire
        # CAN carries the baselines instead (flagged invalid): roll gradient and Kalman filter, not a held value
        assert all(abs(wire[k][1] - baselines[k][0]) <= DBC_STEP_RAD / 2 + 1e-6 for k in hot)
        assert all(abs(wire[k][2] - baselines[k][2]) <= DBC_STEP_RAD / 2 + 1e-6 for k in hot)
        assert len({round(wire[k][1], 4) for k in hot}) > 1  # they follow the car: no held estimate
        # in-family before it: valid once the windows are full; the count is in the app's stats
        assert valid[WARM_UP + 5:injected.start].mean() >= 0.95
        assert app.stats.out_of_envelope == int(flagged.sum()) >= len(hot)
        assert app.stats.reasons["out of envelope"] == int(flagged.sum())
        assert all(int(wire[k][0]) == 1 for k in range(WARM_UP + 5, injected.start) if valid[k])
