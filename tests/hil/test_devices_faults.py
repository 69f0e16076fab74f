"""The fault schedule: windows, targets, magnitudes and seeded draws."""

from __future__ import annotations

import math

import pytest

from edge.errors import EdgeValueError
from hil_sim.faults import FAULT_KINDS, Fault, FaultSchedule


def test_window_is_half_open_and_infinite_by_default():
    f = Fault("stuck", onset_s=1.0, duration_s=0.5)
    assert not f.active(0.999) and f.active(1.0) and f.active(1.499) and not f.active(1.5)
    assert Fault("stuck", onset_s=2.0).active(1e9) and Fault("stuck", 2.0).end_s == math.inf


def test_targets_match_by_name_or_tuple_and_none_matches_all():
    s = FaultSchedule([Fault("can_frame_loss", 0.0, target="VAN_IMU", magnitude=0.3), Fault("can_frame_loss", 0.0, magnitude=0.7)])
    assert len(s.active("can_frame_loss", 1.0, "VAN_IMU")) == 2
    assert len(s.active("can_frame_loss", 1.0, "VAN_CHASSIS")) == 1
    assert len(s.active("can_frame_loss", 1.0, ("can", "VAN_IMU"))) == 2
    assert s.magnitude("can_frame_loss", 1.0, "VAN_CHASSIS") == 0.7
    assert s.magnitude("bus_off", 1.0, default=-1.0) == -1.0


def test_chance_is_seeded_and_follows_the_probability():
    def draws(seed):
        s = FaultSchedule([Fault("i2c_error_rate", 0.0, magnitude=0.25)], seed=seed)
        return [s.chance("i2c_error_rate", 0.1) for _ in range(4000)]

    assert draws(1) == draws(1) and draws(1) != draws(2)
    assert sum(draws(3)) / 4000 == pytest.approx(0.25, abs=0.03)
    none = FaultSchedule()
    assert not any(none.chance("i2c_error_rate", 0.1) for _ in range(10))


def test_unknown_kind_and_negative_duration_are_refused():
    with pytest.raises(EdgeValueError, match="sensor_off"):
        Fault("sensor_broken", 0.0)
    with pytest.raises(EdgeValueError):
        Fault("stuck", 0.0, duration_s=-1)
    assert set(FAULT_KINDS) >= {"sensor_off", "stuck", "noise_burst", "bias_drift", "i2c_error_rate",
                                "can_frame_loss", "can_delay", "bus_off", "camera_freeze", "black_frames"}


def test_event_faults_are_reported_once_by_onset():
    s = FaultSchedule([Fault("brown_out", 0.5, duration_s=0.0, target="imu"), Fault("brown_out", 0.8, target="other")])
    assert s.onsets_between("brown_out", 0.0, 0.49, "imu") == []
    assert [f.onset_s for f in s.onsets_between("brown_out", 0.49, 0.5, "imu")] == [0.5]  # (after, until]
    assert s.onsets_between("brown_out", 0.5, 0.9, "imu") == []  # already past: not again
    assert [f.onset_s for f in s.onsets_between("brown_out", 0.0, 1.0)] == [0.5, 0.8]
