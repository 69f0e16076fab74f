"""Record a lockstep HIL balancer run, replay it through the same inference and control code: bit-identical."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("mcap")

from edge.apps.balancer import BalancerConfig  # noqa: E402
from edge.record import balancer_replay  # noqa: E402
from edge.record.balancer_replay import read_balancer_events, replay_balancer  # noqa: E402
from edge.record.recorder import CAMERA_TOPIC  # noqa: E402


def _record(directory, estimator: str, **record):
    from hil_sim.rigs.balancer import BalancerRig, Push

    with BalancerRig(BalancerConfig(estimator=estimator), record=directory, max_duration_s=3.0,
                     pushes=[Push(1.0, angle_delta_rad=math.radians(3.0))], **record) as rig:
        rig.run(2.0)
    return rig.telemetry


@pytest.fixture(scope="module")
def camera_run(tmp_path_factory):
    directory = tmp_path_factory.mktemp("rec") / "balancer"
    return _record(directory, "camera"), str(directory)


def test_replayed_balancer_estimates_and_motor_commands_are_bit_identical(camera_run):
    live, directory = camera_run
    result = replay_balancer(directory)
    n = live.n_cycles
    assert len(result.t_s) == n and result.identical == n
    assert result.frames_reinferred == live.n_frames and result.estimates_identical == result.frames_reinferred
    assert result.frames_from_record == 0 and result.valid.sum() > 150
    np.testing.assert_array_equal(result.angle_rad, live.cycles("angle_rad"))
    np.testing.assert_array_equal(result.command, live.cycles("command"))
    assert all(c["motors"] for c in result.cycles)        # every cycle drove or stopped the wheels
    assert result.metrics()["control_error_mae_deg"] < 2.0   # the plant's recorded lean as the truth


def test_a_frame_handed_to_the_wrong_event_is_caught(camera_run, monkeypatch):
    _, directory = camera_run
    events, metadata, unfinished = read_balancer_events(directory)
    images = [p for topic, _t, p in events if topic == CAMERA_TOPIC]
    for p in images[len(images) // 2:]:
        p["seq"] += 1                                      # from mid-run on, each frame's pixels one frame late
    monkeypatch.setattr(balancer_replay, "read_balancer_events", lambda _d: (events, metadata, unfinished))
    result = replay_balancer(directory)
    assert result.estimates_identical < result.frames_reinferred - len(images) // 4
    assert result.identical < len(result.t_s)


def test_every_nth_frame_downscaled_replays_from_the_recorded_estimates(camera_run, tmp_path):
    full = next(p for topic, _t, p in read_balancer_events(camera_run[1])[0] if topic == CAMERA_TOPIC)
    directory = tmp_path / "thin"
    live = _record(directory, "camera", record_every=2, record_scale=2)
    images = [p for topic, _t, p in read_balancer_events(directory)[0] if topic == CAMERA_TOPIC]
    assert images and all(p["seq"] % 2 == 0 and p["scale"] == 2 for p in images)
    assert (images[0]["width"], images[0]["height"]) == (full["width"] // 2, full["height"] // 2)
    result = replay_balancer(directory)
    assert result.frames_reinferred == 0                   # nothing full size: nothing re-inferred
    assert result.frames_from_record == live.n_frames and result.identical == live.n_cycles


def test_the_fusion_estimator_replays_its_imu_samples_bit_identically(tmp_path):
    live = _record(tmp_path / "fusion", "fusion")
    result = replay_balancer(tmp_path / "fusion")
    assert result.identical == live.n_cycles and result.imu_missing == 0
    np.testing.assert_array_equal(result.angle_rad, live.cycles("angle_rad"))


def test_a_directory_without_a_recording_says_what_to_give(tmp_path):
    from edge.errors import EdgeValueError

    with pytest.raises(EdgeValueError, match="no finished recording chunk"):
        replay_balancer(tmp_path)
