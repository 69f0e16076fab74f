"""The brake estimator's running-window features against a straightforward numpy reference
(np.mean / np.std over the slice of the last n samples), streaming and batched, plus the layout
names and the trained range."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edge.apps.brake_features import (
    FeatureLayout,
    RunningWindowStats,
    TrainedRange,
    WindowFeatures,
    window_feature_name,
)
from edge.bundle import Normalisation, TensorSpec
from edge.errors import EdgeValueError


def reference(signals: np.ndarray, layout: FeatureLayout, t: int) -> np.ndarray:
    """Feature row at sample t of a (T, S) record, the naive way: slice, np.mean, np.std."""
    row = []
    for signal, kind, n in layout.columns:
        col = signals[:, layout.signals.index(signal)]
        if kind == "value":
            row.append(col[t])
        else:
            window = col[max(0, t - n + 1):t + 1]
            row.append(window.mean() if kind == "mean" else window.std())
    return np.array(row)


NAMES = ["volt", "amp", "volt.mean[10]", "volt.std[10]", "amp.mean[50]", "amp.std[50]", "volt.std[50]", "amp.mean[1]"]


def record(steps: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    volt = 330.0 + np.cumsum(rng.normal(0, 0.05, steps))          # a large offset with small variation
    amp = rng.normal(0, 20, steps) + 40 * np.sin(np.arange(steps) / 50)
    return np.stack([volt, amp], axis=1)


def test_streaming_features_match_the_numpy_reference_over_a_long_record():
    sig = record(20_000)
    feats = WindowFeatures.from_names(NAMES)
    assert feats.signals == ("volt", "amp")
    worst = np.zeros(len(NAMES))
    for t in range(len(sig)):
        row = feats.push(sig[t])
        if t % 97 == 0 or t < 60 or t > len(sig) - 5:
            ref = reference(sig, feats.layout, t)
            # float32 output: compare at float32 resolution of each value (330 V -> 3e-5 V)
            worst = np.maximum(worst, np.abs(row - ref) / np.maximum(np.abs(ref), 1.0))
        assert feats.ready == (t >= 49)
    assert worst.max() < 2e-7, worst  # no drift of the sliding sums over 20 000 samples


@settings(max_examples=40, deadline=None)
@given(windows=st.lists(st.integers(1, 40), min_size=1, max_size=3, unique=True),
       steps=st.integers(1, 120), scale=st.floats(1e-3, 1e3), offset=st.floats(-500, 500), seed=st.integers(0, 10_000))
def test_running_stats_match_numpy_for_any_window_and_length(windows, steps, scale, offset, seed):
    rng = np.random.default_rng(seed)
    x = offset + scale * rng.normal(size=(steps, 2))
    stats = RunningWindowStats(channels=2, windows=windows)
    for t in range(steps):
        stats.push(x[t])
        for k, w in enumerate(windows):
            window = x[max(0, t - w + 1):t + 1]
            np.testing.assert_allclose(stats.mean[k], window.mean(axis=0), rtol=1e-9, atol=1e-9 * (abs(offset) + scale))
            np.testing.assert_allclose(stats.std[k], window.std(axis=0), rtol=1e-6, atol=1e-7 * (abs(offset) + scale))


def test_a_constant_signal_has_zero_std_never_negative_or_nan():
    stats = RunningWindowStats(channels=1, windows=(3, 7))
    for _ in range(100):
        stats.push(np.array([0.1]))
        assert np.all(stats.std >= 0) and np.all(np.isfinite(stats.std))
    np.testing.assert_array_equal(stats.std, 0.0)


def test_batched_features_equal_each_run_streamed_alone():
    runs = np.stack([record(300, seed) for seed in range(3)])
    batched = WindowFeatures.from_names(NAMES, batch=3)
    x, ready = batched.compute(runs)
    assert x.shape == (3, 300, len(NAMES)) and x.dtype == np.float32
    assert not ready[:, :49].any() and ready[:, 49:].all()
    for r in range(3):
        single = WindowFeatures.from_names(NAMES)
        alone = np.array([single.push(runs[r, t]).copy() for t in range(300)])
        np.testing.assert_array_equal(x[r], alone)


def test_reset_starts_fresh_windows_and_readiness():
    sig = record(200)
    feats = WindowFeatures.from_names(NAMES)
    for t in range(120):
        feats.push(sig[t])
    assert feats.ready
    feats.reset()
    assert not feats.ready and feats.count == 0
    for t in range(120, 200):
        row = feats.push(sig[t])
    # after the reset the windows hold only samples from 120 on: the same as a fresh stream there
    np.testing.assert_allclose(row, reference(sig[120:], feats.layout, 79), rtol=2e-7)


def test_layout_names_round_trip_and_bad_names_are_refused():
    assert window_feature_name("motor_torque_nm", "std", 50) == "motor_torque_nm.std[50]"
    layout = FeatureLayout.parse(["a", "b.mean[5]", "a.std[20]"])
    assert layout.signals == ("a", "b") and layout.longest_window == 20
    assert layout.columns == (("a", "value", 1), ("b", "mean", 5), ("a", "std", 20))
    for bad in (["a", "a"], ["a.max[3]"], ["a.mean[0]"], [], ["a[1]"]):
        with pytest.raises(EdgeValueError):
            FeatureLayout.parse(bad)
    with pytest.raises(EdgeValueError, match="shape"):
        WindowFeatures.from_names(["a", "b"]).push(np.zeros(3))


def test_trained_range_reads_the_minmax_normalisation():
    spec = TensorSpec("features", (1, 2), "float32", ("a", "b"), None, None, "NC",
                      Normalisation("minmax", (0.0, 10.0), (100.0, 5.0)))
    env = TrainedRange.from_spec(spec, margin=0.1)
    np.testing.assert_allclose(env.low, [-10.0, 9.5])
    np.testing.assert_allclose(env.high, [110.0, 15.5])
    assert env.outside(np.array([50.0, 12.0])) == []
    assert env.outside(np.array([111.0, 9.0])) == ["a", "b"]
    assert env.outside(np.array([111.0, 9.0]), columns=[1]) == ["b"]
    standard = TensorSpec("features", (1, 2), "float32", ("a", "b"), None, None, "NC",
                          Normalisation("standard", (0.0, 0.0), (1.0, 1.0)))
    with pytest.raises(EdgeValueError, match="minmax"):
        TrainedRange.from_spec(standard)


@pytest.mark.parametrize("batch", [None, 3])
def test_all_windows_at_once_gives_the_bits_of_the_per_window_update(batch):
    """Once every window is full, push updates all windows in one set of array operations; the
    bundles were trained on the per-window update, so both must give identical float64 bits."""
    rng = np.random.default_rng(11)
    shape = (4,) if batch is None else (batch, 4)
    fast, loop = RunningWindowStats(4, (10, 25, 50), batch), RunningWindowStats(4, (10, 25, 50), batch)
    loop._vector_ok = False  # the per-window update only
    for i in range(400):
        if i == 170:
            fast.reset()
            loop.reset()
        x = rng.normal(size=shape) * 30.0 + 5.0
        fast.push(x)
        loop.push(x)
        assert np.array_equal(fast.mean, loop.mean) and np.array_equal(fast.std, loop.std), i
