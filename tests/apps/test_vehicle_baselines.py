"""The roll and sideslip baselines (issue 16): the roll-gradient model, the kinematic integrator with
its drift correction and the single-track Kalman filter, on the device's code path."""

from __future__ import annotations

import math

import numpy as np
import pytest

from edge.apps.hybrid_physics import VehicleConstants
from edge.apps.vehicle_baselines import (
    BaselineSignals,
    KinematicSideslip,
    RollGradient,
    baselines_over_runs,
    roll_gradient_rad_per_mps2,
)
from edge.errors import EdgeValueError


@pytest.fixture(scope="module")
def van():
    from export.recipes.hybrid_estimator import vehicle_constants
    from hil_sim.plants.vehicle import VAN

    return VAN, vehicle_constants(VAN)


def _dlc(vehicle, speed_kmh=60, mu=1.0):
    from hil_sim.scenarios.manoeuvres import double_lane_change
    from hil_sim.scenarios.van import seed000_dataset

    return seed000_dataset([double_lane_change(vehicle, speeds_kmh=[speed_kmh], mu=[mu], direction=["left"])], 50.0,
                           stable_only=False)


def test_the_roll_gradient_reads_the_steady_roll_off_the_measured_lateral_acceleration(van):
    from hil_sim.plants.vehicle import VehicleModel

    params, constants = van
    model = VehicleModel(params, batch=1)
    model.reset(vx_mps=20.0)
    model.set_controls(steer_road_rad=0.02, throttle=0.15)
    model.step(6.0)  # a steady turn
    s = model.signals()
    assert roll_gradient_rad_per_mps2(constants) == pytest.approx(params.roll_gradient_rad_per_mps2())
    assert RollGradient(constants).step(s["ay_mps2"][0]) == pytest.approx(s["true_roll_rad"][0], rel=0.03)


def test_the_kinematic_integrator_bounds_a_sensor_bias_instead_of_ramping(van):
    _, constants = van
    kin = KinematicSideslip(constants, 0.02, washout_s=2.0)
    bias = 0.1  # m/s² on the lateral accelerometer, driving straight at 20 m/s
    values = [kin.step(bias, 0.0, 20.0) for _ in range(2000)]  # 40 s
    settled = bias / constants.ay_sensor_gain / 20.0 * 0.02 / (1 - math.exp(-0.02 / 2.0))
    assert values[-1] == pytest.approx(settled, rel=1e-6) and abs(values[-1] - values[-500]) < 1e-6
    assert kin.step(bias, 0.0, 1.0) == 0.0  # below the speed floor: held at 0


def test_the_kalman_filter_tracks_the_sideslip_of_the_vehicle_its_constants_describe(van):
    params, constants = van
    data = _dlc(params, 40)  # the linear range, where the single-track model is the vehicle
    out = baselines_over_runs(constants, 0.02, data["run"], data)
    truth = data["true_sideslip_rad"]

    def rmse(p):
        return float(np.sqrt(np.mean((p - truth) ** 2)))
    assert rmse(out["sideslip"]["single_track_kf"]) < 0.15 * rmse(0 * truth)
    assert rmse(out["sideslip"]["single_track_kf"]) < rmse(out["sideslip"]["kinematic"])


def test_every_run_starts_from_a_fresh_state_as_on_the_device_after_a_gap(van):
    params, constants = van
    one = _dlc(params, 50)
    two = {k: np.concatenate([v, v]) for k, v in one.items()}
    two["run"] = np.r_[np.zeros(len(one["run"]), int), np.ones(len(one["run"]), int)]
    out = baselines_over_runs(constants, 0.02, two["run"], two)
    n = len(one["run"])
    for name in ("kinematic", "single_track_kf"):
        np.testing.assert_array_equal(out["sideslip"][name][:n], out["sideslip"][name][n:])
    stepper = BaselineSignals(constants, 0.02)
    first = [stepper.step(one["ay_mps2"][i], one["yaw_rate_rads"][i], one["road_wheel_angle_rad"][i], one["vx_mps"][i])
             for i in range(n)]
    assert first[-1][2] == out["sideslip"]["single_track_kf"][n - 1]


def test_the_record_round_trips_and_a_broken_one_is_refused(van):
    _, constants = van
    record = BaselineSignals(constants, 0.02).to_record()
    again = BaselineSignals.from_record(record)
    assert again.constants == constants and again.dt_s == 0.02
    with pytest.raises(EdgeValueError):
        BaselineSignals.from_record({"vehicle": {"mass_kg": 1.0}, "dt_s": 0.02})
    with pytest.raises(EdgeValueError):
        BaselineSignals.from_record({"vehicle": constants.to_dict()})
    with pytest.raises(EdgeValueError):
        VehicleConstants.from_dict({**constants.to_dict(), "mass_kg": -1.0})


def test_the_measurements_hold_the_filter_to_the_vehicle_when_its_constants_are_wrong(van):
    import dataclasses

    from edge.apps.vehicle_baselines import SingleTrackKalman

    params, constants = van
    wrong = dataclasses.replace(constants, cornering_front_n_per_rad=0.6 * constants.cornering_front_n_per_rad,
                                yaw_inertia_kgm2=1.5 * constants.yaw_inertia_kgm2)
    data = _dlc(params, 60)
    truth = data["true_yaw_rate_rads"]

    def yaw_rate_rmse(**noise):
        kf = SingleTrackKalman(wrong, 0.02, **noise)
        est = []
        for i in range(len(truth)):
            kf.step(data["road_wheel_angle_rad"][i], data["vx_mps"][i], data["yaw_rate_rads"][i], data["ay_mps2"][i])
            est.append(kf.x[1])
        return float(np.sqrt(np.mean((np.array(est) - truth) ** 2)))
    open_loop = yaw_rate_rmse(yaw_rate_noise_rads=1e3, ay_noise_mps2=1e3)  # measurements ignored: the model alone
    assert yaw_rate_rmse() < 0.3 * open_loop


def _nis_mean_over(constants, data, **options):
    from edge.apps.vehicle_baselines import SingleTrackKalman

    kf = SingleTrackKalman(constants, 0.02, **options)
    out = []
    for i in range(len(data["run"])):
        kf.step(data["road_wheel_angle_rad"][i], data["vx_mps"][i], data["yaw_rate_rads"][i], data["ay_mps2"][i])
        out.append((kf.nis, kf.nis_mean))
    return np.array(out)


def test_the_innovations_are_small_on_the_nominal_vehicle_and_large_on_one_with_half_its_cornering_stiffness(van):
    import dataclasses

    from edge.apps.vehicle_baselines import KF_HOLDS_BELOW_NIS, NIS_TIME_CONSTANT_S
    from hil_sim.scenarios.van import add_sensor_noise

    params, constants = van
    half = dataclasses.replace(params, tyre=dataclasses.replace(params.tyre, b_lat=params.tyre.b_lat / 2), name="half")
    nominal = _nis_mean_over(constants, add_sensor_noise(_dlc(params, 60), seed=5))
    softer = _nis_mean_over(constants, add_sensor_noise(_dlc(half, 60), seed=5))
    settled = slice(25, None)  # past the first 0.5 s (the app's windows fill in the same time)
    assert np.isfinite(nominal[settled]).all()
    # the linear nominal model explains the nominal van: the averaged NIS stays under the threshold
    assert nominal[settled, 1].max() < KF_HOLDS_BELOW_NIS
    # half the cornering stiffness: the model's yaw rate and a_y are wrong once it steers
    steering = np.abs(_dlc(half, 60)["road_wheel_angle_rad"][settled]) > 0.005
    assert np.median(softer[settled, 1][steering]) > 5 * np.median(nominal[settled, 1][steering])
    assert np.median(softer[settled, 1][steering]) > 2 * KF_HOLDS_BELOW_NIS
    # the average is the NIS's own exponential average, normalised by its weight (not biased to 0 at start)
    decay = math.exp(-0.02 / NIS_TIME_CONSTANT_S)
    s = w = 0.0
    for k in range(40):
        s, w = decay * s + (1 - decay) * nominal[k, 0], decay * w + (1 - decay)
    assert nominal[39, 1] == pytest.approx(s / w, rel=1e-12)


def test_the_fallback_picks_the_filter_below_the_threshold_and_the_network_otherwise():
    from edge.apps.vehicle_baselines import SideslipFallback

    rule = SideslipFallback(0.2)
    assert rule.choose(0.05, 0.01, 0.1) == (0.01, SideslipFallback.BASELINE)
    assert rule.choose(0.05, 0.01, 0.3) == (0.05, SideslipFallback.NETWORK)
    assert rule.choose(0.05, 0.01, math.nan) == (0.05, SideslipFallback.NETWORK)  # the filter not running
    values, source = rule.choose(np.array([0.05, 0.05, 0.05]), np.array([0.01, 0.01, 0.01]), np.array([0.1, 0.3, np.nan]))
    np.testing.assert_array_equal(values, [0.01, 0.05, 0.05]) and np.testing.assert_array_equal(source, [1, 0, 0])
    with pytest.raises(EdgeValueError):
        SideslipFallback(0.0)
