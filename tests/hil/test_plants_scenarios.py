"""Scenarios: the seed-001 slip-hysteresis labels, manoeuvre grids run into datasets, noise, npz."""

from __future__ import annotations

import numpy as np
import pytest

from edge.errors import EdgeValueError
from hil_sim.plants.vehicle import FORMULA_STUDENT, VAN
from hil_sim.scenarios.dataset import (
    DEFAULT_SENSOR_NOISE,
    concatenate,
    control_rate_hz,
    load_npz,
    run_manoeuvre,
    save_npz,
)
from hil_sim.scenarios.labels import GRIP, PREP, SlipHysteresisLabeller, max_wheel_slip, slip_hysteresis_labels
from hil_sim.scenarios.manoeuvres import (
    braking_lockup,
    constant_radius,
    double_lane_change,
    grid,
    random_steer,
    sine_steer,
    standstill_launch,
    step_steer,
)

# -- labels ---------------------------------------------------------------------------------------

def test_hysteresis_enters_on_instantaneous_slip_and_leaves_on_the_rolling_mean():
    slip = np.array([0.0, 0.5, 2.1, 0.2, 0.2, 0.2, 0.2, 0.2, 0.2, 0.2])
    labels = slip_hysteresis_labels(slip, threshold_mps=2.0, exit_multiplier=0.5, event="LOCKUP", history=5)
    # history at k: mean of the last ≤5 samples; at k=3: (0, .5, 2.1, .2)/4 = 0.7 < 1.0 → exit
    assert list(labels[:3]) == [GRIP, GRIP, "LOCKUP"]
    assert labels[3] == GRIP
    # a slower decay keeps the event: mean stays ≥ β·T for a while
    slip2 = np.array([2.5, 1.5, 1.2, 0.9, 0.6, 0.3, 0.1, 0.1, 0.1])
    labels2 = slip_hysteresis_labels(slip2, 2.0, 0.5, "EV", history=5)
    means = [np.mean(slip2[max(0, k - 4):k + 1]) for k in range(len(slip2))]
    first_exit = next(k for k, m in enumerate(means) if m < 1.0)
    assert all(lab == "EV" for lab in labels2[:first_exit]) and labels2[first_exit] == GRIP
    # below T, never entered, whatever the mean
    assert set(slip_hysteresis_labels(np.full(10, 1.99), 2.0, 0.5)) == {GRIP}


def test_prep_resets_the_machine_and_magnitudes_count():
    labeller = SlipHysteresisLabeller(1.0, 0.5, "LOCKUP", history=3)
    assert labeller.update(-3.0) == "LOCKUP"                       # a locked wheel: negative slip
    assert labeller.update(0.0, prep=True) == PREP
    assert not labeller.in_event and labeller.update(0.4) == GRIP
    assert list(max_wheel_slip(np.array([[0.1, -2.0], [0.3, 0.5], [0.0, 1.0], [-0.2, 0.0]]))) == [0.3, 2.0]
    with pytest.raises(EdgeValueError):
        SlipHysteresisLabeller(1.0, 1.5)


# -- manoeuvres and datasets ----------------------------------------------------------------------

def test_grid_is_a_cartesian_product():
    g = grid(a=[1, 2, 3], b=["x", "y"])
    assert len(g["a"]) == 6 and set(zip(g["a"], g["b"], strict=True)) == {(a, b) for a in (1, 2, 3) for b in "xy"}
    with pytest.raises(EdgeValueError):
        grid(a=[])


def test_double_lane_change_dataset_follows_the_path_and_has_the_seed_000_columns():
    m = double_lane_change(VAN, speeds_kmh=[80], mu=[1.0], direction=["left", "right"])
    data = run_manoeuvre(m, rate_hz=50)
    rows = len(data["t_s"])
    per_run = rows // 2
    assert set(np.unique(data["run"])) == {0, 1}
    np.testing.assert_allclose(np.diff(data["t_s"][:per_run]), 0.02)
    for name in ("ax_mps2", "ay_mps2", "roll_rate_rads", "yaw_rate_rads", "steering_wheel_angle_rad", "vx_mps",
                 "true_roll_rad", "true_sideslip_rad", "cond_speed_kmh", "cond_mu", "run_stable"):
        assert data[name].shape == (rows,), name
    left = data["run"] == 0
    right = data["run"] == 1
    assert data["true_y_m"][left].max() == pytest.approx(3.5, abs=0.6)
    assert data["true_y_m"][right].min() == pytest.approx(-3.5, abs=0.6)
    assert abs(data["true_y_m"][left][-1]) < 0.8                       # back in the first lane
    np.testing.assert_allclose(data["true_vx_mps"][left], 80 / 3.6, atol=0.6)
    assert data["run_stable"].all()
    # mirror images: left and right runs have opposite roll
    np.testing.assert_allclose(data["true_roll_rad"][left], -data["true_roll_rad"][right], atol=1e-9)


def test_noise_is_on_the_sensors_only_and_reproducible():
    m = step_steer(VAN, speeds_kmh=[60], steering_wheel_deg=[60], mu=[1.0], direction=["left"], duration_s=1.5, step_at_s=0.5)
    clean = run_manoeuvre(m, 50)
    noisy = run_manoeuvre(m, 50, noise="default", seed=3)
    again = run_manoeuvre(m, 50, noise="default", seed=3)
    other = run_manoeuvre(m, 50, noise="default", seed=4)
    residual = noisy["ay_mps2"] - clean["ay_mps2"]
    assert np.std(residual) == pytest.approx(DEFAULT_SENSOR_NOISE["ay_mps2"], rel=0.3)
    np.testing.assert_array_equal(noisy["true_sideslip_rad"], clean["true_sideslip_rad"])
    np.testing.assert_array_equal(noisy["ay_mps2"], again["ay_mps2"])
    assert not np.array_equal(noisy["ay_mps2"], other["ay_mps2"])
    with pytest.raises(EdgeValueError, match="truth"):
        run_manoeuvre(m, 50, noise={"true_roll_rad": 0.1})


def test_lockup_scenario_labels_the_event_after_the_brake_and_not_before():
    m = braking_lockup(speeds_kmh=[60], brake=[1.0], mu=[0.3, 1.0], duration_s=3.0)
    data = run_manoeuvre(m, rate_hz=20)
    assert control_rate_hz(20) == 100
    for run in (0, 1):
        rows = data["run"] == run
        t, labels = data["t_s"][rows], data["label"][rows]
        assert set(labels[t < 1.5]) == {GRIP}
        assert (labels[t > 1.8] == "LOCKUP").any()
    low_mu = data["run"] == 0
    assert data["is_event"][low_mu].mean() > 0.3
    assert data["cond_mu"][low_mu][0] == 0.3


def test_standstill_launch_labels_wheelspin():
    data = run_manoeuvre(standstill_launch(throttle=[1.0], mu=[0.3], duration_s=2.5), rate_hz=20)
    t, labels = data["t_s"], data["label"]
    assert set(labels[t < 1.0]) == {GRIP}
    assert (labels == "STANDSTILL").mean() > 0.3
    assert data["max_slip_mps"].max() > 10.0


def test_sine_steer_ramps_the_speed_like_seed_000():
    m = sine_steer(VAN, steering_wheel_deg=[60], frequency_hz=[0.5], mu=[0.85], duration_s=6.0,
                   speed_from_kmh=30, speed_to_kmh=36)
    data = run_manoeuvre(m, 50)
    assert data["true_vx_mps"][-1] * 3.6 == pytest.approx(36, abs=1.5)
    swa = data["steering_wheel_angle_rad"]
    assert np.degrees(swa.max()) == pytest.approx(60, abs=0.5)


def test_constant_radius_and_random_steer_run():
    data = run_manoeuvre(constant_radius(VAN, radius_m=40.0, mu=[1.0], duration_s=6.0), 50)
    radius = np.hypot(data["true_x_m"], data["true_y_m"] - 40.0)
    assert np.all(np.abs(radius[data["t_s"] > 3.0] - 40.0) < 1.5)
    rand = run_manoeuvre(random_steer(FORMULA_STUDENT, speeds_kmh=[40], mu=[1.0], duration_s=3.0, seed=1), 20)
    assert np.std(rand["steering_wheel_angle_rad"][rand["t_s"] > 2.0]) > np.radians(8)


def test_datasets_concatenate_and_round_trip_through_npz(tmp_path):
    a = run_manoeuvre(step_steer(VAN, speeds_kmh=[40], steering_wheel_deg=[40], mu=[1.0], direction=["left"], duration_s=1.0), 20)
    b = run_manoeuvre(braking_lockup(speeds_kmh=[40], brake=[1.0], mu=[0.5], duration_s=1.0), 20)
    both = concatenate([a, b])
    assert set(np.unique(both["run"])) == {0, 1}
    assert both["label"][: len(a["t_s"])].tolist() == [""] * len(a["t_s"])
    assert np.isnan(both["cond_brake"][: len(a["t_s"])]).all()
    path = tmp_path / "data.npz"
    save_npz(both, path)
    back = load_npz(path)
    assert set(back) == set(both)
    for name in both:
        np.testing.assert_array_equal(back[name], both[name])
