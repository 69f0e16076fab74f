"""Closed-loop HIL tests of the balancer app with the shipped camera-angle CNN.

Lockstep (one process, simulated clock: deterministic, faster than real time): the inference and control
roles talk only through the real shared-memory slot; every estimate reaches the controller one camera
frame (10 ms) after its exposure, with sensor noise on every frame. The real-time test runs the two
roles as two OS processes and kills the inference process.

"Within one control period" is measured from the moment the failsafe's staleness condition becomes
true: the last estimate's capture stamp + ``max_estimate_age_s`` (35 ms); the stop is read off the
ordered gpiozero pin log (both motors braked: ENA high, IN1 = IN2 = low).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from edge.apps.balancer import STATE_CODES, BalancerConfig
from hil_sim.faults import Fault, FaultSchedule
from hil_sim.rigs.balancer import BalancerRig, Push, motor_stop_time

REPO = Path(__file__).resolve().parents[2]
BUNDLE = REPO / "models" / "camera_angle_64.edgebundle"
PERIOD = BalancerConfig().control_period_s
MOTOR_PINS = (BalancerConfig().pins.left_motor, BalancerConfig().pins.right_motor)


@pytest.fixture(scope="module")
def model():
    import edge.runtime

    assert BUNDLE.exists(), f"the shipped camera-angle bundle is missing: {BUNDLE}"
    m = edge.runtime.load(BUNDLE, num_threads=1)
    yield m
    m.close()


def run_rig(model, duration_s: float, **kwargs):
    config = kwargs.pop("config", BalancerConfig())
    with BalancerRig(config, model=model, **kwargs) as rig:
        run = rig.run(duration_s)
        events = list(rig.plant.factory.event_log.events)
        return run, run.metrics(), events


def drive_events_after(events, t_s: float) -> list:
    """Pin events after ``t_s`` that energise a motor in a direction (IN1 or IN2 going high)."""
    drive_pins = {f"GPIO{p}" for m in MOTOR_PINS for p in m[:2]}
    return [e for e in events if e.t_s > t_s and e.pin in drive_pins and e.state > 0]


@pytest.mark.slow
def test_camera_estimator_alone_balances_for_60_s(model):
    run, m, _ = run_rig(model, 60.0, theta0_rad=math.radians(2.0))
    assert not m["fell"] and m["balanced_s"] == pytest.approx(60.0)
    assert m["failsafe"]["lost_events"] == 0 and m["falls_detected"] == 0
    assert m["rms_tilt_deg"] < 2.0
    assert m["max_travel_m"] < 1.0
    assert m["estimator_frames"] > 5900
    assert m["estimator_mae_deg"] < 2.0         # on a rendered room (the seed's 2.01° is on photographs)
    # every angle the controller used was at least one frame old: the delay is real
    ages = run.telemetry.cycles("age_s")
    assert np.min(ages[np.isfinite(ages)][1:]) >= BalancerConfig().frame_period_s - 1e-9


def test_recovers_from_a_5_degree_push(model):
    run, m, _ = run_rig(model, 8.0, theta0_rad=math.radians(1.0), pushes=[Push(3.0, angle_delta_rad=math.radians(5.0))])
    assert not m["fell"] and m["failsafe"]["lost_events"] == 0
    s = run.series()
    before = np.degrees(s["true_rad"][s["t_s"] < 3.0][-1])
    after = np.degrees(s["true_rad"][(s["t_s"] >= 3.0) & (s["t_s"] < 3.02)])
    assert np.max(after) - before > 4.5                                # the push did tilt it by 5°
    settled = s["t_s"] > 5.0
    assert np.max(np.abs(np.degrees(s["true_rad"][settled]))) < 3.0   # and it is back up within 2 s


def test_holds_with_a_one_frame_delay_and_heavy_camera_noise(model):
    # 3x the default sensor noise, in another room the CNN never saw
    run, m, _ = run_rig(model, 8.0, camera_noise_std=6.0, scene_seed=3_000_007, inference_latency_s="frame")
    assert not m["fell"] and m["failsafe"]["lost_events"] == 0
    assert m["rms_tilt_deg"] < 3.0


def test_camera_freeze_stops_the_motors_within_one_control_period_and_never_rearms_after_the_fall(model):
    faults = FaultSchedule([Fault("camera_freeze", onset_s=3.0, duration_s=2.0, target="camera")])
    run, m, events = run_rig(model, 7.0, faults=faults, stop_after_fall_s=None)
    cfg = BalancerConfig()
    tel = run.telemetry
    last_stamp = np.max(tel.frames("capture_t_s")[tel.frames("capture_t_s") < 3.0])
    t_stale = last_stamp + cfg.max_estimate_age_s
    t_stop = motor_stop_time(events, MOTOR_PINS, after_s=t_stale - PERIOD)
    assert t_stale <= t_stop <= t_stale + PERIOD
    assert m["failsafe"]["stale_events"] >= 1
    # frozen for 2 s the robot falls; when frames return it is on the floor: the tilt latch holds
    assert m["fell"] and m["falls_detected"] == 1
    assert drive_events_after(events, t_stop) == []
    assert tel.cycles("state")[-1] == STATE_CODES["fallen"]


def test_a_short_camera_freeze_stops_the_motors_and_control_resumes(model):
    faults = FaultSchedule([Fault("camera_freeze", onset_s=3.0, duration_s=0.06, target="camera")])
    run, m, events = run_rig(model, 7.0, faults=faults)
    assert m["failsafe"]["stale_events"] == 1 and m["failsafe"]["recoveries"] == 1
    assert not m["fell"]
    state = run.telemetry.cycles("state")
    assert (state == STATE_CODES["lost"]).sum() >= 2 and state[-1] == STATE_CODES["ok"]


def test_killed_inference_role_stops_the_motors_within_one_control_period(model):
    run, m, events = run_rig(model, 5.0, kill_inference_at_s=2.5, stop_after_fall_s=None)
    tel = run.telemetry
    t_stale = np.max(tel.frames("capture_t_s")) + BalancerConfig().max_estimate_age_s
    t_stop = motor_stop_time(events, MOTOR_PINS, after_s=t_stale - PERIOD)
    assert t_stale <= t_stop <= t_stale + PERIOD
    assert drive_events_after(events, t_stop) == []
    assert m["failsafe"]["stale_events"] == 1 and m["failsafe"]["recoveries"] == 0


def test_black_frames_are_a_non_finite_estimate_and_stop_the_motors(model):
    faults = FaultSchedule([Fault("black_frames", onset_s=2.0, duration_s=0.05, target="camera")])
    run, m, events = run_rig(model, 5.0, faults=faults)
    assert m["failsafe"]["nonfinite_events"] == 1
    assert m["failsafe"]["recoveries"] == 1 and not m["fell"]


def test_fusion_rides_through_a_camera_gap_the_camera_alone_does_not(model):
    faults = lambda: FaultSchedule([Fault("camera_freeze", onset_s=3.0, duration_s=0.15, target="camera")])  # noqa: E731
    _, camera, _ = run_rig(model, 6.0, faults=faults(), stop_after_fall_s=None)
    _, fusion, _ = run_rig(model, 6.0, faults=faults(), config=BalancerConfig(estimator="fusion"))
    assert camera["failsafe"]["stale_events"] == 1                   # the camera alone has to stop
    assert fusion["failsafe"]["lost_events"] == 0 and not fusion["fell"]   # the gyro carries the estimate


@pytest.mark.parametrize("kind", ["sensor_off", "stuck"])
def test_fusion_falls_back_to_the_camera_when_the_imu_fails_stays_upright_and_resumes(model, kind):
    # The campaign's defect: a failed IMU made the fusion estimate NaN, the motors stopped and it fell.
    faults = FaultSchedule([Fault(kind, onset_s=1.5, duration_s=0.5, target="imu")], seed=1)
    with BalancerRig(BalancerConfig(estimator="fusion"), model=model, faults=faults) as rig:
        run = rig.run(3.5)
        m, estimator = run.metrics(), rig.control.estimator
    assert not m["fell"] and m["failsafe"]["lost_events"] == 0 and m["falls_detected"] == 0
    assert m["estimator_modes"]["camera_only_events"] == 1 and m["estimator_modes"]["fusion_resumes"] == 1
    assert estimator.mode == "fusion"                           # back on the gyro after the fault
    assert 10 < m["estimator_modes"]["camera_only_cycles"] < 100    # the fault's 50 cycles, less stuck's detection
    assert np.isfinite(run.telemetry.cycles("angle_rad")[5:]).all()


def test_lockstep_runs_are_deterministic(model):
    def once():
        run, _, events = run_rig(model, 1.5, pushes=[Push(0.5, angle_delta_rad=0.03)])
        tel = run.telemetry
        return tel.cycle[: tel.n_cycles, :9].copy(), [(e.t_s, e.pin, e.state) for e in events]

    (a, ea), (b, eb) = once(), once()
    np.testing.assert_array_equal(a, b)
    assert ea == eb


def test_imu_complementary_filter_balances_the_seed_reference():
    with BalancerRig(BalancerConfig(estimator="imu"), theta0_rad=math.radians(3.0)) as rig:
        m = rig.run(6.0).metrics()
    assert not m["fell"] and m["rms_tilt_deg"] < 1.5


@pytest.mark.slow
def test_killed_inference_process_stops_the_motors_within_one_control_period():
    """Two OS processes on the wall clock; SIGKILL the inference process while it balances."""
    from hil_sim.rigs.balancer import run_realtime

    cfg = BalancerConfig()
    run = run_realtime(cfg, bundle=BUNDLE, duration_s=3.0, kill_inference_at_s=1.5, stop_after_fall_s=None,
                       on_progress=lambda _l: None)
    m = run.metrics()
    assert math.isfinite(m["inference_killed_at_s"])
    tel = run.telemetry
    t = tel.cycles("t_s")
    state = tel.cycles("state")
    after_kill = (t - run.t_start_s) >= m["inference_killed_at_s"]
    lost = np.flatnonzero(after_kill & (state == STATE_CODES["lost"]))
    # (on an overloaded machine the robot can fall before the kill: then say so, with the control's reason)
    fell_before = not after_kill[np.argmax(state == STATE_CODES["fallen"])] if (state == STATE_CODES["fallen"]).any() else False
    assert lost.size, ("the control role never noticed the dead inference process"
                       + (f"; it had latched a fall before the kill: {run.rig.control.fall_reason} "
                          f"(loop {m['loop']}, latency {m['latency']})" if fell_before else ""))
    first = lost[0]
    assert not np.any(state[first:] == STATE_CODES["ok"])          # it never resumed (lost, then latched
    assert state[-1] == STATE_CODES["fallen"]                       # as a fall once blind for max_blind_s)
    t_stale = run.last_stamp_s + cfg.max_estimate_age_s            # the moment the estimate went stale
    assert t[first - 1] < t_stale + 1e-6                           # the cycle before still saw it fresh ...
    t_stop = motor_stop_time(run.pin_events, MOTOR_PINS, after_s=t[first])
    assert t[first] <= t_stop < (t[first + 1] if first + 1 < len(t) else math.inf)   # ... this cycle stopped them
    # so t_stop − t_stale < one control period + however late the OS woke that cycle (no wall-clock bound
    # asserted: the machine is shared); the figure is printed for the record
    print(f"stop {1e3 * (t_stop - t_stale):.2f} ms after the estimate went stale; cycle lateness "
          f"{1e3 * (t[first] - t[first - 1] - cfg.control_period_s):.2f} ms")
    assert drive_events_after(run.pin_events, t_stop) == []
    assert run.extra["inference_exit_code"] == -9                 # it really was killed (SIGKILL)


@pytest.mark.slow
def test_a_model_flashed_mid_run_takes_over_between_frames_and_a_wrong_one_is_refused(tmp_path):
    """`edge run balancer --bundle DIR` on a flash target: v2 flashed at 2 s takes over between two
    frames and the robot keeps balancing; the 96 px CNN flashed at 4 s (another input shape) is refused."""
    from edge.deploy.flash import flash
    from tests.model_factory import reversioned_bundle, wait_until_settled

    target = tmp_path / "robot"
    flash(BUNDLE, target)
    v2 = reversioned_bundle(BUNDLE, tmp_path / "camera_angle_64_v2.edgebundle", "9.9.9")
    with BalancerRig(BalancerConfig(), bundle=target, theta0_rad=math.radians(1.0)) as rig:
        first = rig.reloader.version
        rig.at(2.0, lambda _t: flash(v2, target))
        rig.at(2.5, lambda _t: wait_until_settled(rig.reloader))
        rig.at(4.0, lambda _t: flash(REPO / "models" / "camera_angle_96.edgebundle", target))
        rig.at(4.5, lambda _t: wait_until_settled(rig.reloader))
        run = rig.run(6.0)
        m = run.metrics()
        assert "9.9.9" not in first and "9.9.9" in rig.reloader.version
        assert rig.inference.model_swaps == 1 and rig.reloader.swaps == 1
        rejection = rig.reloader.last_rejection
        assert rejection is not None and "camera_angle_96" in rejection.version and rejection.step == "interface"
    assert not m["fell"] and m["failsafe"]["lost_events"] == 0
    assert m["estimator_mae_deg"] < 2.0


def _test_photo(scene: str):
    from export import photos

    if not photos.available(photos.TEST):
        pytest.skip(photos.TEST.apt_line)
    return photos.load(photos.TEST, scenes=[scene])[0].image


# An outdoor and an indoor scene of the test source (export.photos.TEST), chosen before the model was
# run on them; the model never trained or was selected on that source. The goal of issue 17, not met:
# the shipped 64 px CNN reads these photos at 6.3° / 4.0° MAE and the robot falls within 1.2-2.7 s in
# all four runs (tilt beyond 20°). strict: the day a bundle balances here, the marker must go.
@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="issue 17: the shipped CNN does not read real photographs well enough to balance")
@pytest.mark.parametrize("scene", ["aitzgorri", "Wine"])
@pytest.mark.parametrize("estimator", ["camera", "fusion"])
def test_balances_60_s_with_a_5_degree_push_in_front_of_a_real_photograph(model, estimator, scene):
    cfg = BalancerConfig(estimator=estimator)
    run, m, _ = run_rig(model, 60.0, config=cfg, photo=_test_photo(scene), theta0_rad=math.radians(2.0),
                        pushes=[Push(20.0, angle_delta_rad=math.radians(5.0))])
    assert not m["fell"] and m["balanced_s"] == pytest.approx(60.0), m
    assert m["falls_detected"] == 0
    after = np.abs(run.telemetry.cycles("angle_rad")[2000:2100])
    assert np.max(after) > math.radians(3.0)          # the push did tilt it
