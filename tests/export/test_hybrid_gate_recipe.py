"""The hybrid recipe scores its cascade with the app's gates: the innovation gate's average over the
table's rows (restarted per run, as the app restarts its physics) and the smaller of the two weights."""

from __future__ import annotations

import math

import numpy as np
import pytest

from edge.apps.hybrid_gates import InnovationGate
from export.recipes.hybrid_estimator import (
    CONSISTENCY_ONLY,
    GATED,
    OBSERVER_NIS,
    RATE_HZ,
    VEHICLE_FEATURES,
    compare,
    innovation_means,
    innovation_weights,
)


def test_innovation_means_step_the_app_gate_over_every_row_and_restart_per_run():
    rng = np.random.default_rng(3)
    nis = rng.uniform(0.0, 0.3, 60)
    nis[10] = math.nan                      # the observer restarted (below its minimum speed)
    run = np.repeat([0, 1], 30)
    means = innovation_means({"run": run, OBSERVER_NIS: nis})
    for rows in (range(0, 30), range(30, 60)):
        gate = InnovationGate(1 / RATE_HZ)
        for i in rows:
            gate.update(float(nis[i]))
            assert means[i] == pytest.approx(gate.nis_mean, nan_ok=True)
    assert math.isnan(means[10]) and means[30] == pytest.approx(nis[30])   # a new run starts afresh
    w = innovation_weights(means)
    assert w.shape == (60, 2) and np.all(w[10] == 0.0)


def test_compare_weighs_by_the_smaller_gate_and_keeps_the_consistency_gate_alone_beside_it():
    rng = np.random.default_rng(4)
    n, window = 200, 4
    x = np.zeros((n, window, len(VEHICLE_FEATURES)))
    x[:, :, VEHICLE_FEATURES.index("vx_mps")] = 20.0
    x[:, -1, 0] = 0.01 * np.sin(np.arange(n) / 20.0)
    x[:, -1, 1] = 0.1 * np.sin(np.arange(n) / 20.0)
    x[:, -1, VEHICLE_FEATURES.index("ay_mps2")] = 20.0 * x[:, -1, 1]
    y = rng.normal(0.0, 0.002, (n, 2))                 # the truth's correction of the physics
    pred = y + rng.normal(0.0, 0.001, (n, 2))          # a network close to it
    limits = [0.05, 0.5]
    off = compare("vehicle", x, y, {"m": pred}, limits, innovation=np.zeros((n, 2)))
    for q in ("sideslip", "yaw_rate"):
        assert off[q]["m" + GATED] == pytest.approx(off[q]["physics"])      # innovation 0: the physics alone
        assert off[q]["m" + CONSISTENCY_ONLY] < off[q]["physics"]           # the consistency gate alone corrects
    on = compare("vehicle", x, y, {"m": pred}, limits, innovation=np.ones((n, 2)))
    for q in ("sideslip", "yaw_rate"):
        assert on[q]["m" + GATED] == pytest.approx(on[q]["m" + CONSISTENCY_ONLY])
