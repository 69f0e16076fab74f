"""The input envelope (issue 16): a Mahalanobis distance over the normalised features with a threshold
from the training set's quantile, stored as JSON numbers, checked cheaply on the device."""

from __future__ import annotations

import json

import numpy as np
import pytest

from edge.bundle import TensorSpec
from edge.errors import BundleError
from edge.runtime.envelope import envelope_from_entry, fit_envelope


def _correlated(n: int, seed: int) -> np.ndarray:
    """Three features: a, 2a + small noise, and an independent one, with physical offsets and scales."""
    rng = np.random.default_rng(seed)
    a = rng.normal(size=n)
    return np.stack([10 + 3 * a, -5 + 6 * a + 0.3 * rng.normal(size=n), 100 * rng.normal(size=n)], axis=1)


def _spec(width: int, shape: tuple[int, ...] | None = None) -> TensorSpec:
    return TensorSpec(name="features", dtype="float32", shape=shape or (1, width),
                      feature_names=tuple(f"f{i}" for i in range(width)))


def _entry(train: np.ndarray) -> dict:
    record = fit_envelope(train, source="test")
    return json.loads(json.dumps({"name": "features", "envelope": record,
                                  "training_range": {"min": train.min(axis=0).tolist(), "max": train.max(axis=0).tolist()}}))


def test_distance_is_the_mahalanobis_distance_of_the_training_covariance():
    train = _correlated(4000, 0)
    env = envelope_from_entry(_entry(train), _spec(3), "test")
    x = np.array([12.0, -1.5, 40.0])
    d = x - train.mean(axis=0)
    cov = np.cov(train.T, bias=False)
    # the ridge (1e-6 on the correlation) only keeps it invertible
    assert env.distance(x) == pytest.approx(float(np.sqrt(d @ np.linalg.inv(cov) @ d)), rel=2e-2)


def test_fresh_in_distribution_windows_pass_and_a_broken_correlation_is_flagged_within_the_ranges():
    train, fresh = _correlated(4000, 0), _correlated(2000, 1)
    env = envelope_from_entry(_entry(train), _spec(3), "test")
    flagged = np.mean([not env.inside(row) for row in fresh])
    assert flagged < 0.01
    # every feature well inside its own range, but b no longer follows a: only the distance sees it
    odd = np.array([10 + 3 * 1.0, -5 + 6 * -1.0, 0.0])
    assert all(train.min(axis=0) < odd) and all(odd < train.max(axis=0))
    assert not env.inside(odd) and env.features_out_of_range() == []
    assert "Mahalanobis distance" in env.reason()
    assert env.checks == len(fresh) + 1 and env.outside_count >= 1


def test_a_feature_beyond_its_training_range_is_flagged_and_named():
    train = _correlated(4000, 0)
    env = envelope_from_entry(_entry(train), _spec(3), "test")
    x = train.mean(axis=0).copy()
    x[2] = train[:, 2].max() + 0.5 * np.ptp(train[:, 2])  # beyond the 10 % margin
    assert not env.inside(x) and env.features_out_of_range() == ["f2"]
    x[2] = train[:, 2].mean()
    assert env.inside(x)


def test_a_window_of_rows_is_as_far_out_as_its_farthest_row():
    train = _correlated(4000, 0)
    env = envelope_from_entry(_entry(train), _spec(3, (1, 8, 3)), "test")
    window = _correlated(8, 5)[None]
    far = window.copy()
    far[0, 3, 1] += 30.0
    assert env.distance(far) == pytest.approx(max(env.distance(r) for r in far[0]))
    assert env.distance(far) > env.distance(window)
    assert env.inside(window) and not env.inside(far)


def test_no_envelope_is_none_and_a_malformed_one_is_a_bundle_error():
    train = _correlated(500, 0)
    assert envelope_from_entry({"name": "features"}, _spec(3), "test") is None
    good = _entry(train)
    for broken in ({"kind": "knn"}, {"whitening": [[1.0]]}, {"threshold": -1.0}, {"scale": [0.0, 1.0, 1.0]},
                   {"mean": [1.0, float("nan"), 2.0]}):
        entry = {**good, "envelope": {**good["envelope"], **broken}}
        with pytest.raises(BundleError):
            envelope_from_entry(entry, _spec(3), "test")
    with pytest.raises(BundleError):
        envelope_from_entry({**good, "envelope": "mahalanobis"}, _spec(3), "test")


def test_a_constant_feature_does_not_make_the_envelope_singular():
    train = _correlated(1000, 0)
    train[:, 1] = 7.0
    env = envelope_from_entry(_entry(train), _spec(3), "test")
    assert np.isfinite(env.distance(train[0])) and env.inside(train[0])
    moved = train[0].copy()
    moved[1] = 7.5  # the constant feature moved: beyond its (zero-width) range
    assert not env.inside(moved)
