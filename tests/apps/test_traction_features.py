"""The traction detector's 29 features: the streaming code against seed 001's formulas written out
independently (vectorised numpy), causality, resets, and the dataset builder using the same code."""

from __future__ import annotations

import os

import numpy as np
import pytest

from edge.apps.traction_features import CLASSES, FEATURES, N_FEATURES, RAW_CHANNELS, TractionFeatures, features_of_run
from edge.errors import EdgeValueError

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def reference_features(raw: np.ndarray) -> np.ndarray:
    """Seed 001 §2.4.1 over one run, vectorised, written from the paper (not from the module)."""
    fl, fr, rl, rr, ax, ay, az, p, q, r, rpm, steer = raw.T
    wheels = raw[:, :4]

    def diff(x):
        return np.concatenate([[0.0], np.diff(x)])

    front, rear = (fl + fr) / 2, (rl + rr) / 2
    v0 = np.maximum(0.0, front)
    # causal 3-sample rolling median (shorter at the start of the run)
    v = np.array([np.median(v0[max(0, k - 2):k + 1]) for k in range(len(v0))])
    ratio = np.where(v > 0.1, (rear - front) / np.where(v > 0.1, v, 1.0), 0.0)
    d = steer * v
    ok = (v > 1.0) & (np.abs(d) > 1e-6)
    gain = np.where(ok, r / np.where(ok, d, 1.0), 0.0)
    cols = [fl, fr, rl, rr, ax, ay, az, p, q, r, rpm,
            diff(rpm), diff(fl), diff(fr), diff(rl), diff(rr),
            front, rear, (fl + rl) - (fr + rr), np.var(wheels, axis=1),
            v, ratio, gain, np.tanh(gain),
            diff(ax), diff(ay), diff(r), fl - fr, rl - rr]
    return np.stack(cols, axis=1)


def random_run(n=60, seed=0):
    rng = np.random.default_rng(seed)
    speed = np.concatenate([np.zeros(5), np.linspace(0, 25, n - 5)])   # from rest: the masks switch on
    raw = np.empty((n, len(RAW_CHANNELS)))
    raw[:, :4] = speed[:, None] + rng.normal(0, 0.5, (n, 4))
    raw[:, 4:7] = rng.normal([1, 0, 9.81], [2, 2, 0.1], (n, 3))
    raw[:, 7:10] = rng.normal(0, 0.3, (n, 3))
    raw[:, 10] = 3000 + 100 * np.arange(n)
    raw[:, 11] = rng.normal(0, 0.2, n)
    raw[7, 11] = 1e-9   # |δ·v| under 1e-6: yaw gain 0
    return raw


def test_feature_list_is_29_named_features_and_controls_are_not_features():
    assert N_FEATURES == 29 and len(set(FEATURES)) == 29
    assert not {"throttle", "brake", "steering_wheel_angle_rad", "steering_rate"} & set(FEATURES)
    assert CLASSES[0] == "GRIP" and len(CLASSES) == 6


def test_streaming_features_match_the_seeds_formulas():
    raw = random_run()
    np.testing.assert_allclose(features_of_run(raw), reference_features(raw), rtol=1e-12, atol=1e-12)


def test_features_are_causal_a_future_sample_changes_nothing_before_it():
    raw = random_run(seed=3)
    changed = raw.copy()
    changed[40:] += 5.0
    a, b = features_of_run(raw), features_of_run(changed)
    np.testing.assert_array_equal(a[:40], b[:40])
    assert not np.allclose(a[40], b[40])


def test_reset_starts_a_new_run_and_update_reuses_one_buffer():
    raw = random_run(seed=1)
    feats = TractionFeatures()
    for row in raw[:10]:
        out = feats.update(row)
    first = out
    feats.reset()
    again = feats.update(raw[30])
    assert again is first                                  # the same preallocated row
    np.testing.assert_allclose(again, features_of_run(raw[30:31])[0])   # differences 0, median of one
    with pytest.raises(EdgeValueError, match="12 channels"):
        feats.update(raw[0, :11])


def test_edge_feature_module_imports_only_numpy_and_stdlib(heavy_imports):
    assert heavy_imports("edge.apps.traction_features") == []


def test_dataset_builder_computes_features_with_the_device_code_and_labels_by_slip():
    from hil_sim.scenarios.traction import TINY_GRID, run_windows, simulate_runs, windows

    runs = simulate_runs({"lockup": TINY_GRID["lockup"]}, noise_seed=5)
    assert len(runs) == 1
    run = runs[0]
    np.testing.assert_array_equal(run.features, features_of_run(run.raw))
    # a hard brake at 70 km/h on μ 0.5 locks the wheels: the slip label enters at T = 3 m/s
    assert set(np.unique(run.labels)) == {0, CLASSES.index("LOCKUP")}
    onset = np.flatnonzero(run.labels)[0]
    assert run.max_slip_mps[onset] >= 3.0 and np.all(run.max_slip_mps[:onset] < 3.0)
    # windows: the first sample pre-padded, stride 1, the label of the last step
    w = run_windows(run.features)
    assert w.shape == (len(run.features), 20, N_FEATURES)
    np.testing.assert_array_equal(w[0], np.repeat(run.features[:1], 20, axis=0))
    np.testing.assert_array_equal(w[25], run.features[6:26])
    x, y, ids = windows(runs)
    np.testing.assert_array_equal(y, run.labels)


def test_time_to_detect_counts_early_detections_negative_and_misses():
    from hil_sim.scenarios.traction import time_to_detect

    labels = np.array([0] * 10 + [2] * 10 + [0] * 10 + [3] * 5 + [0] * 5)
    pred = np.zeros_like(labels)
    pred[7:18] = 2          # 3 samples (0.15 s) before the first onset
    ttd, missed = time_to_detect(pred, labels, rate_hz=20.0)
    assert ttd == [pytest.approx(-0.15)] and missed == 1
    pred[32] = 3            # 2 samples after the second onset
    ttd, missed = time_to_detect(pred, labels, rate_hz=20.0)
    assert ttd == [pytest.approx(-0.15), pytest.approx(0.1)] and missed == 0
