"""The cascaded hybrid tyre-load estimator (S4's third output): the shipped bundle in lockstep HIL over
edge_sim against the quarter car run offline, and its failsafe under CAN faults, NaN and speeds outside
the trained envelope."""

from __future__ import annotations

import contextlib
import math
import os

import numpy as np
import pytest

from edge.apps.hybrid_physics import QuarterCarConstants, quarter_car_over_runs
from edge.errors import EdgeValueError

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
BUNDLE = os.path.join(REPO, "models", "hybrid_tyre_load.edgebundle")
DT = 0.01
DBC_STEP_N = 0.5  # TYRE_LOAD_ESTIMATE's TyreLoad resolution


def test_app_module_imports_only_numpy_and_stdlib(heavy_imports):
    assert heavy_imports("edge.apps.tyre_load_estimator") == []


can = pytest.importorskip("can")
pytest.importorskip("cantools")

from edge.apps.tyre_load_estimator import SLOT_FIELDS, TyreLoadEstimator, open_tyre_load_estimator  # noqa: E402
from tests.apps import _can_app  # noqa: E402


def constants(model) -> QuarterCarConstants:
    return QuarterCarConstants.from_dict(model.manifest.raw["training"]["physics"]["quarter_car"])


def test_lockstep_hil_beats_the_quarter_car_and_matches_it_run_offline(model, can_root, recording):
    from hil_sim.devices.can_node import vehicle_mapping
    from hil_sim.rigs.tyre_load import run_tyre_load_sim

    recorder = recording(model)
    window = model.inputs[0].shape[1]
    r = run_tyre_load_sim(recorder, can_root=can_root, seed=3)
    # 6 km/h, last bump at 21 m, 6 m after it: 27 m / (6/3.6 m/s) = 16.2 s
    assert len(r.t_s) == 1620
    assert r.reasons[0].startswith("no frame yet") and not r.valid[:window].any() and r.valid[window:].all()
    assert r.physics_resets == 1 and len(recorder.calls) == int(r.valid.sum())
    # the quarter car the app ran is the dataset builder's over the decoded road height (one code path)
    feats = list(vehicle_mapping("tyre_load").features)
    road = r.sensors[1:, feats.index("road_height_m")]
    offline = quarter_car_over_runs(constants(model), DT, np.zeros(len(road)), road)
    np.testing.assert_allclose(r.physics[1:], offline, rtol=0, atol=1e-9)
    # the model saw the window of [physics, sensors] rows, the last row this cycle's
    last = recorder.calls[-1][0]
    assert last[-1, 0] == pytest.approx(r.physics[-1], abs=0.5)  # float32 of a ~4.3 kN load
    np.testing.assert_allclose(last[-1, 1:], r.sensors[-1][[feats.index(f) for f in model.inputs[0].feature_names[1:]]],
                               rtol=1e-6, atol=1e-6)
    # wire and slot carry the estimate
    wire = r.wire[r.valid]
    assert np.all(wire[:, 1] == 1) and np.max(np.abs(wire[:, 0] - r.estimate[r.valid])) <= DBC_STEP_N / 2 + 1e-6
    np.testing.assert_allclose(r.slot[r.valid][:, 0], r.estimate[r.valid], rtol=1e-9)
    np.testing.assert_allclose(r.slot[r.valid][:, 1], r.physics[r.valid], rtol=1e-9)
    # live, on the held-out 1/7/5 cm track: the road-height noise the quarter car passes through
    # (0.5 mm x 250 kN/m = 125 N) is mostly gone from the hybrid (measured 0.144 -> 0.028 kN, INT8)
    m = r.metrics
    assert m["physics_rmse_kn"] > 0.1 and m["hybrid_rmse_kn"] < 0.35 * m["physics_rmse_kn"], m
    # the 7 cm bump swings the load by kilonewtons: the estimate follows it
    assert np.ptp(r.truth) > 3000 and np.ptp(r.estimate[r.valid]) > 0.9 * np.ptp(r.truth)
    assert r.loop.overruns == 0


def test_frame_loss_invalidates_restarts_the_quarter_car_and_refills_the_window(model, can_root, recording):
    from hil_sim.faults import Fault, FaultSchedule
    from hil_sim.rigs.tyre_load import run_tyre_load_sim

    recorder = recording(model)
    window = model.inputs[0].shape[1]
    faults = FaultSchedule([Fault("can_frame_loss", onset_s=2.0, duration_s=0.3, target="CORNER_FL_SUSPENSION",
                                  magnitude=1.0)])
    r = run_tyre_load_sim(recorder, can_root=can_root, faults=faults, seed=3, duration_s=3.5)
    t = np.round(r.t_s, 6)
    stale = (t >= 2.02) & (t < 2.3)  # the 1.99 s frame is older than 25 ms from 2.02 s; frames return at 2.30 s
    reasons = np.array(r.reasons, dtype=object)
    assert all(reason.startswith("stale input body_accel_mps2") for reason in reasons[stale])
    assert np.isnan(r.physics[stale]).all()  # the quarter car did not run on stale inputs
    refill = (t >= 2.3) & (t < 2.3 + (window - 1) * DT - 1e-9)
    assert all(reason.startswith("window filling") for reason in reasons[refill])
    assert not r.valid[stale | refill].any() and r.valid[t >= 2.3 + (window - 1) * DT - 1e-9].all()
    assert r.physics_resets == 2 and r.app_stats["recoveries"] == 1
    assert len(recorder.calls) == int(r.valid.sum()) and all(np.isfinite(c).all() for c in recorder.calls)
    # CAN: the last valid load held, flagged invalid; slot: NaN, valid 0
    before = int(np.flatnonzero(t == 2.01)[0])
    held = r.wire[stale]
    assert np.all(held[:, 1] == 0) and np.max(np.abs(held[:, 0] - r.estimate[before])) <= DBC_STEP_N / 2 + 1e-6
    assert np.isnan(r.slot[stale][:, :2]).all() and np.all(r.slot[stale][:, 2] == 0.0)


class CornerSignals:
    """The corner's sensors rolling on a flat road at ``speed_mps``."""

    def __init__(self, speed_mps: float):
        self.speed_mps = speed_mps

    def __call__(self, t_s: float) -> dict[str, float]:
        return {"body_accel_mps2": 0.0, "suspension_deflection_m": 0.0, "suspension_velocity_mps": 0.0,
                "road_height_m": 0.0, "speed_mps": self.speed_mps}


@contextlib.contextmanager
def _virtual_corner(channel: str, speed_mps: float, wrap=lambda source: source):
    """(the clock, the app's CanSource, ``wrap``-ped) with the corner's ECU sending
    :class:`CornerSignals` on a python-can ``virtual`` channel."""
    from edge.drivers.can_source import CanSource
    from hil_sim.clock import SimClock
    from hil_sim.rigs.tyre_load import TyreLoadRig

    clock = SimClock()
    with _can_app.virtual_ecu("tyre_load", CornerSignals(speed_mps), clock, TyreLoadRig.messages, channel=channel,
                     node_name="corner_ecu") as ecu:
        yield clock, wrap(CanSource(ecu.app_bus, ecu.db, ecu.mapping, clock=clock, stale_after_s=0.025))


def test_nan_road_height_is_never_fed_to_the_model_and_the_quarter_car_restarts(model, recording, nan_source):
    recorder = recording(model)
    window = model.inputs[0].shape[1]
    with (_virtual_corner("tyre-nan", 6 / 3.6, lambda s: nan_source(s, "road_height_m")) as (clock, source),
          TyreLoadEstimator(recorder, source, clock=clock) as app):
        results = _can_app.step_with_nan(app, source, clock, DT, 80, range(30, 40))
        valid = np.array([e.valid for e in results])
        assert all(e.reason.startswith("non-finite input road_height_m") for e in results[30:40])
        assert all(math.isnan(e.tyre_load_pm_n) for e in results[30:40])
        assert not valid[30:40 + window - 1].any() and valid[40 + window - 1:].all()
        assert app.physics_resets == 2
        assert len(recorder.calls) == int(valid.sum()) and all(np.isfinite(c).all() for c in recorder.calls)
        # restarted at rest on the flat road: the quarter car reads the static load again
        assert results[40].tyre_load_pm_n == pytest.approx(constants(model).static_load_n, abs=1e-6)
        # standing on a flat road the estimate is the corner's weight
        assert results[-1].tyre_load_n == pytest.approx(constants(model).static_load_n, rel=0.03)


@pytest.mark.parametrize("speed_kmh", [2.0, 30.0])
def test_speeds_outside_the_trained_envelope_give_no_estimate(model, recording, speed_kmh):
    recorder = recording(model)
    with (_virtual_corner(f"tyre-speed-{speed_kmh:g}", speed_kmh / 3.6) as (clock, source),
          TyreLoadEstimator(recorder, source, clock=clock) as app):
        results = []
        for k in range(40):
            clock.advance_to(k * DT)
            results.append(app.step())
        assert not any(e.valid for e in results) and recorder.calls == []
        assert results[-1].reason.startswith(f"speed {speed_kmh / 3.6:.2f} m/s outside the trained range")
        # the quarter car keeps running outside the envelope, so estimates resume at once inside it
        assert math.isfinite(results[-1].tyre_load_pm_n)


def test_app_refuses_a_mapping_without_the_road_height_and_a_bundle_without_quarter_car_constants(model):
    from edge.drivers.can_source import CanSource
    from hil_sim.devices.can_node import load_vehicle_db, vehicle_mapping

    full = vehicle_mapping("tyre_load")
    with _can_app.silent_bus("tyre-refuse") as bus:
        _can_app.assert_refuses_mappings_lacking(TyreLoadEstimator, model, bus, full, feature="road_height_m")

        class NoPhysics:
            def __init__(self, inner):
                self.inner, self.inputs, self.outputs, self.selection = inner, inner.inputs, inner.outputs, inner.selection
                self.manifest = type("M", (), {"raw": {"training": {}}, "rate_hz": 100.0})()

        with pytest.raises(EdgeValueError, match="training.physics.quarter_car"):
            TyreLoadEstimator(NoPhysics(model), CanSource(bus, load_vehicle_db(), full))
        with open_tyre_load_estimator(model, bus, full, db=load_vehicle_db()) as app:
            assert app.window == model.inputs[0].shape[1]
            _can_app.assert_waits_for_the_first_frame(app, SLOT_FIELDS, 100.0, "tyre_load_n")


def test_edge_run_tyre_load_sim_command(sim_command, capsys):
    from edge.cli import main

    summary = sim_command("tyre-load", BUNDLE, "--speed-kmh", "9", "--bumps-cm", "6,2,4", "--duration", "6")
    assert summary["cycles"] == 600 and summary["valid_cycles"] == 600 - 20
    assert summary["speed_kmh"] == 9 and summary["bumps_m"] == [0.06, 0.02, 0.04]
    m = summary["metrics_over_valid_cycles"]
    assert m["hybrid_rmse_kn"] < m["physics_rmse_kn"]
    assert main(["run", "tyre-load", BUNDLE, "--sim", "--bumps-cm", "a,b"]) != 0
    assert "--bumps-cm: expected comma-separated heights in cm, got 'a,b'" in capsys.readouterr().err


@pytest.mark.slow
def test_tiny_recipe_builds_a_bundle_the_app_runs(tmp_path, can_root):
    from export.recipes.hybrid_estimator import RecipeConfig, build
    from hil_sim.rigs.tyre_load import run_tyre_load_sim

    out = tmp_path / "tiny_tyre.edgebundle"
    result = build(RecipeConfig.tiny("tyre_load"), out)
    ev = result.manifest["training"]["evaluation"]["runs"]["bumps_6kmh_1_7_5cm"]["with_sensor_noise"]
    assert set(ev) == {"tyre_load"} and ev["tyre_load"]["physics"] > 0
    assert result.manifest["inputs"][0]["envelope"]["threshold"] > 0   # every export fits the training envelope
    r = run_tyre_load_sim(str(out), can_root=can_root, duration_s=1.0, backend="onnx")
    # No frame at 0 s, then the 8-row window fills; every later cycle is an estimate or, the tiny grid's
    # envelope being narrow, flagged out of it (the guard: not run, published invalid, counted).
    out_of_envelope = r.app_stats["out_of_envelope"]
    assert r.valid.sum() + out_of_envelope == 100 - 8 and r.app_stats["invalid_cycles"] == 8 + out_of_envelope
    assert np.isfinite(r.estimate[r.valid]).all()


@pytest.mark.slow
def test_hot_reload_swaps_between_cycles_and_restarts_the_quarter_car_for_new_constants(tmp_path, can_root):
    """`edge run tyre-load DIR`: v2 (same corner) takes over without an invalid cycle; v3 (a stiffer
    tyre in its physics constants) takes over too, and the quarter car restarts with it while the
    window refills."""
    pytest.importorskip("ai_edge_litert")
    from edge.deploy.flash import flash
    from hil_sim.rigs.tyre_load import run_tyre_load_sim
    from tests.model_factory import reversioned_bundle, wait_until_settled

    target = tmp_path / "corner-ecu"
    flash(BUNDLE, target)
    v2 = reversioned_bundle(BUNDLE, tmp_path / "tyre_v2.edgebundle", "9.9.8")

    def stiffer(manifest):
        manifest["training"]["physics"]["quarter_car"]["tyre_n_per_m"] *= 1.1

    v3 = reversioned_bundle(BUNDLE, tmp_path / "tyre_v3.edgebundle", "9.9.9", edit=stiffer)
    r = run_tyre_load_sim(str(target), can_root=can_root, backend="tflite", duration_s=8.0,
                          reload_options={"poll_interval_s": 0.05, "warmup_calls": 3},
                          at=[(2.0, lambda app: flash(v2, target)), (2.2, lambda app: wait_until_settled(app.reloader)),
                              (5.0, lambda app: flash(v3, target)), (5.2, lambda app: wait_until_settled(app.reloader))])
    versions = r.versions
    swaps = [k for k in range(1, len(versions)) if versions[k] != versions[k - 1]]
    assert len(swaps) == 2 and "9.9.8" in versions[swaps[0]] and "9.9.9" in versions[swaps[1]], sorted(set(versions))
    assert 2.0 <= r.t_s[swaps[0]] <= 2.3 and 5.0 <= r.t_s[swaps[1]] <= 5.3
    first_valid = int(np.argmax(r.valid))
    assert r.valid[first_valid:swaps[1]].all()          # the same corner: the swap cost no estimate
    window = 20
    assert r.reasons[swaps[1]] == f"window filling (1/{window} rows)"  # another tyre: the physics restarted
    assert not r.valid[swaps[1]:swaps[1] + window - 1].any() and r.valid[swaps[1] + window - 1:].all()
    assert r.physics_resets == 2 and r.app_stats["model_swaps"] == 2
