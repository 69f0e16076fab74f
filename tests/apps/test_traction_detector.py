"""The traction-loss detector: the live state machine, the shipped bundles on a fresh held-out noise
draw, the app in lockstep HIL over edge_sim against the models run offline, and its behaviour under
lost frames, NaN inputs and bus-off (state UNKNOWN, flagged invalid, the model never fed a bad window)."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

pytest.importorskip("can")
pytest.importorskip("cantools")

import edge.runtime  # noqa: E402
from edge.apps.traction_detector import (  # noqa: E402
    SLOT_FIELDS,
    STATES,
    TractionDetector,
    TractionStateMachine,
    open_traction_detector,
)
from edge.apps.traction_features import CLASSES, features_of_run  # noqa: E402
from edge.errors import EdgeValueError  # noqa: E402
from hil_sim.faults import Fault, FaultSchedule  # noqa: E402
from tests.apps._can_app import virtual_ecu  # noqa: E402

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
MODELS = os.path.join(REPO, "models")
SINGLE = os.path.join(MODELS, "traction_gru.edgebundle")
STAGE1 = os.path.join(MODELS, "traction_stage1.edgebundle")
STAGE2 = os.path.join(MODELS, "traction_stage2.edgebundle")
PROB_STEP = 0.004   # FS_TRACTION_STATE's probability resolution

# Bounds on a fresh noise draw of the held-out grid (INT8 TFLite through edge.runtime). The shipped
# bundles' own figures are in models/README.md; an untrained model (the tiny recipe's) fails these.
ACCURACY_BOUND = 0.92
MACRO_F1_BOUND = 0.75


@pytest.fixture(scope="module")
def models():
    pytest.importorskip("ai_edge_litert")
    loaded = {name: edge.runtime.load(path, backend="tflite", num_threads=1)
              for name, path in (("single", SINGLE), ("stage1", STAGE1), ("stage2", STAGE2))}
    yield loaded
    for m in loaded.values():
        m.close()


def p(grip, event=None, strength=None):
    """Class probabilities: P(GRIP) = grip, the rest on one event class (name)."""
    out = np.zeros(len(CLASSES))
    out[0] = grip
    out[CLASSES.index(event or "LOCKUP")] = 1.0 - grip
    return out


# ---- the state machine ---------------------------------------------------------------------------

def test_state_machine_needs_consecutive_evidence_to_enter_and_to_leave():
    sm = TractionStateMachine(enter_threshold=0.5, exit_threshold=0.3, enter_cycles=2, exit_cycles=3)
    lockup = STATES.index("LOCKUP")
    assert sm.update(p(0.2)) == STATES.index("GRIP")         # one event window: not yet
    assert sm.update(p(0.9)) == STATES.index("GRIP")         # broken streak
    assert sm.update(p(0.3)) == STATES.index("GRIP")
    assert sm.update(p(0.4)) == lockup                       # two in a row: event
    # inside the hysteresis band (P(event) between exit 0.3 and enter 0.5) the event holds
    assert [sm.update(p(0.6)) for _ in range(5)] == [lockup] * 5
    assert sm.update(p(0.8)) == lockup and sm.update(p(0.8)) == lockup
    assert sm.update(p(0.2)) == lockup                       # one event window resets the calm count
    assert [sm.update(p(0.9)) for _ in range(3)] == [lockup, lockup, STATES.index("GRIP")]


def test_state_machine_switches_event_type_only_on_consistent_evidence():
    sm = TractionStateMachine(enter_threshold=0.5, enter_cycles=2, exit_cycles=3)
    sm.update(p(0.1, "LIFTOFF"))
    assert sm.update(p(0.1, "LIFTOFF")) == STATES.index("LIFTOFF")
    assert sm.update(p(0.1, "UNDERSTEER")) == STATES.index("LIFTOFF")    # one window of another type
    assert sm.update(p(0.1, "LIFTOFF")) == STATES.index("LIFTOFF")
    sm.update(p(0.1, "UNDERSTEER"))
    assert sm.update(p(0.1, "UNDERSTEER")) == STATES.index("UNDERSTEER")
    with pytest.raises(EdgeValueError, match="exit <= enter"):
        TractionStateMachine(enter_threshold=0.4, exit_threshold=0.6)


def test_detector_modules_import_only_numpy_and_stdlib(heavy_imports):
    assert heavy_imports("edge.apps.traction_detector") == []


# ---- the shipped bundles offline ------------------------------------------------------------------

@pytest.mark.slow
def test_shipped_bundles_meet_bounds_on_a_fresh_held_out_noise_draw(models):
    from export.recipes.traction_loss import classification_report, two_stage_predict
    from hil_sim.scenarios.traction import HELD_OUT_GRID, simulate_runs, windows

    manifest = models["single"].manifest.raw
    assert manifest["rate_hz"] == 20 and manifest["outputs"][0]["class_labels"] == list(CLASSES)
    assert manifest["training"]["dataset"]["held_out_runs"]       # the recipe evaluated on the held-out grid
    runs = simulate_runs(HELD_OUT_GRID, noise_seed=4321)          # a noise draw the recipe never used
    x, y, run = windows(runs)

    def logits(model):
        return np.array([np.array(model(x[i:i + 1]))[0] for i in range(len(x))])

    single = classification_report(logits(models["single"]).argmax(1), y, CLASSES, run)
    assert single["accuracy"] > ACCURACY_BOUND and single["macro_f1"] > MACRO_F1_BOUND, single
    assert single["time_to_detect"]["missed"] <= 2, single["time_to_detect"]
    threshold = models["stage1"].manifest.raw["training"]["two_stage"]["threshold"]
    two = classification_report(two_stage_predict(logits(models["stage1"]), logits(models["stage2"]), threshold), y,
                                CLASSES, run)
    assert two["accuracy"] > ACCURACY_BOUND and two["macro_f1"] > MACRO_F1_BOUND, two


# ---- the app in lockstep HIL ---------------------------------------------------------------------

@pytest.mark.slow
def test_lockstep_hil_two_stage_matches_the_models_offline_and_detects_the_lockup(models, can_root):
    from export.recipes.traction_loss import softmax
    from hil_sim.rigs.traction import run_traction_sim

    r = run_traction_sim(models["stage1"], "lockup", stage2=models["stage2"], can_root=can_root, seed=3)
    assert r.two_stage and len(r.t_s) == 100
    # no frame before the first cycle, then 19 samples to fill the 1 s window: valid from cycle 20 on
    assert r.reasons[0].startswith("no frame yet") and not r.valid[:20].any() and r.valid[20:].all()
    assert np.all(r.state[:20] == 0) and np.all(r.state[20:] > 0)
    # the same artifacts loaded afresh, fed windows of features computed from the raw channels decoded off the bus
    feats = features_of_run(r.raw[1:])                       # the app's feature stream starts at cycle 1
    win = np.stack([feats[k - 19:k + 1] for k in range(19, len(feats))]).astype(np.float32)
    s1 = edge.runtime.load(STAGE1, artifact=r.artifact, num_threads=1)
    s2 = edge.runtime.load(STAGE2, artifact=r.artifact, num_threads=1)
    with s1, s2:
        p1 = softmax(np.array([np.array(s1(w[None]))[0] for w in win], dtype=np.float64))[:, 1]
        p2 = softmax(np.array([np.array(s2(w[None]))[0] for w in win], dtype=np.float64))
    expected = np.concatenate([(1 - p1)[:, None], p1[:, None] * p2], axis=1)
    np.testing.assert_allclose(r.probabilities[20:], expected, atol=1e-6)
    # what went on the wire (decoded by the ECU) and into the slot
    wire = r.wire[r.valid]
    assert np.all(wire[:, 0] == r.state[r.valid]) and np.all(wire[:, 1] == 1)
    assert np.max(np.abs(wire[:, 2:8] - r.probabilities[r.valid])) <= PROB_STEP / 2 + 1e-9
    assert np.all(np.diff(r.wire[:, 8]) % 16 == 1)            # the alive counter steps every frame
    np.testing.assert_allclose(r.slot[r.valid][:, 1:7], r.probabilities[r.valid], atol=1e-12)
    assert np.all(r.slot[r.valid][:, 0] == r.state[r.valid]) and np.all(r.slot[r.valid][:, -1] == 1)
    # against the plant's slip label: the lock-up is found, early or within 0.3 s, and held
    m = r.metrics
    assert m["events"] == 1 and m["events_detected"] == 1 and m["time_to_detect_s"] < 0.3, m
    assert m["state_accuracy"] > 0.85, m
    assert r.app_stats["inferences"] == int(r.valid.sum()) and r.loop.overruns == 0


@pytest.mark.slow
def test_lost_frames_make_the_window_invalid_state_unknown_and_refill_before_detecting(models, can_root, recording):
    from hil_sim.rigs.traction import run_traction_sim

    recorder = recording(models["single"])
    faults = FaultSchedule([Fault("can_frame_loss", onset_s=2.0, duration_s=0.5, target="FS_WHEEL_SPEEDS", magnitude=1.0)])
    r = run_traction_sim(recorder, "lockup", can_root=can_root, faults=faults, seed=3)
    t = np.round(r.t_s, 6)
    # stale after 2.5 periods (125 ms): the wheel-speed frame of 1.99 s is too old from 2.15 s on;
    # the first frame after the fault (2.5 s) starts a new window, full 19 cycles later (3.45 s)
    lost = (t >= 2.15) & (t < 2.5)
    refill = (t >= 2.5) & (t < 3.45)
    assert not r.valid[lost | refill].any() and r.valid[(t >= 1.0) & (t < 2.15)].all() and r.valid[t >= 3.45].all()
    assert all(reason.startswith("stale input wheel_speed_fl_mps") for reason in np.array(r.reasons, dtype=object)[lost])
    assert all(reason.startswith("window filling") for reason in np.array(r.reasons, dtype=object)[refill])
    # no detection claimed: UNKNOWN and invalid on the wire, NaN probabilities in the slot
    assert np.all(r.state[lost | refill] == 0) and np.all(r.wire[lost | refill][:, :2] == 0)
    assert np.all(r.wire[lost | refill][:, 2:8] == 0)
    assert np.isnan(r.slot[lost | refill][:, 1:7]).all() and np.all(r.slot[lost | refill][:, -1] == 0)
    # the model ran exactly on the valid cycles, never on a window with a stale or NaN sample in it
    assert len(recorder.calls) == int(r.valid.sum()) and all(np.isfinite(c).all() for c in recorder.calls)
    assert r.app_stats["window_resets"] == 2     # the wait for the first frame, and the loss


class NanInjectingSource:
    """A real CanSource whose ``features()`` reports NaN for one channel on chosen cycles (a decoder or
    gateway fault the wire format cannot carry); everything else is passed through."""

    def __init__(self, inner, channel, cycles):
        self.inner = inner
        self.index = inner.feature_names.index(channel)
        self.cycles = set(cycles)
        self.calls = 0

    def features(self, out=None):
        values, stale = self.inner.features(out)
        if self.calls in self.cycles:
            values[self.index] = np.nan
        self.calls += 1
        return values, stale

    def __getattr__(self, name):
        return getattr(self.inner, name)


@pytest.mark.slow
def test_nan_input_resets_the_window_and_no_detection_is_claimed(models, can_root, recording):
    from edge.drivers.can_source import CanSource
    from hil_sim.clock import SimClock

    clock = SimClock()
    recorder = recording(models["single"])
    with _powerover_ecu(clock, "nan", can_root) as ecu:
        can_source = CanSource(ecu.app_bus, ecu.db, ecu.mapping, clock=clock, stale_after_s=0.125)
        source = NanInjectingSource(can_source, "yaw_rate_rads", {30})
        app = TractionDetector(recorder, source, clock=clock)
        results = []
        for _ in range(60):
            results.append(app.step())
            clock.sleep(0.05)
        valid = np.array([d.valid for d in results])
        assert valid[21:30].all() and not valid[30:50].any() and valid[50:].all()
        assert results[30].reason == "non-finite input yaw_rate_rads" and results[30].state == 0
        assert results[31].reason.startswith("window filling (1/20")
        assert len(recorder.calls) == int(valid.sum()) and all(np.isfinite(c).all() for c in recorder.calls)
        assert app.stats.reasons["non-finite input"] == 1
        app.close()
        app.close()   # safe twice


def _powerover_ecu(clock, channel: str, can_root: str):
    """The car's ECU (:class:`~hil_sim.rigs.traction.TractionRig`'s frames) sending the FS plant
    driven through the rig's powerover run on ``clock``, and the app's bus, on an ``edge_sim``
    channel under ``can_root``."""
    from hil_sim.plants.vehicle import VehiclePlant
    from hil_sim.rigs.traction import TractionRig, sim_manoeuvre

    m = sim_manoeuvre("powerover")
    plant = VehiclePlant(m.vehicle, road=m.road, initial_speed_mps=float(m.initial_speed_mps[0]), driver=m.driver)
    plant.attach(clock)
    return virtual_ecu("formula_student", lambda t: (plant.advance_to(t), plant.signals(t))[1], clock,
                       TractionRig.messages, channel=channel, can_root=can_root)


@pytest.mark.slow
def test_bus_off_flags_unknown_and_recovers(models, can_root):
    from hil_sim.rigs.traction import run_traction_sim

    faults = FaultSchedule([Fault("bus_off", onset_s=1.5, duration_s=0.4, target="fs_ecu")])
    r = run_traction_sim(models["single"], "standstill", can_root=can_root, faults=faults, seed=3, duration_s=3.5)
    t = np.round(r.t_s, 6)
    during = (t >= 1.55) & (t < 1.9)
    assert not r.valid[during].any() and np.all(r.state[during] == 0)
    assert np.isnan(r.wire[during][:, 0]).all()     # the controller is bus-off: nothing reaches the wire
    assert r.valid[t >= 2.95].all()                  # a full window after the restart
    assert r.app_stats["publish_failures"] > 0 and r.can_stats["source"]["recoveries"] == 1


def test_app_refuses_wrong_models_and_mappings(models):
    import can

    from edge.drivers.can_source import CanSource, SignalMapping
    from hil_sim.devices.can_node import load_vehicle_db, vehicle_mapping

    full = vehicle_mapping("formula_student")
    db = load_vehicle_db()
    bus = can.Bus(interface="virtual", channel="fs-refuse")
    try:
        with pytest.raises(EdgeValueError, match="stage 2"):
            TractionDetector(models["stage1"], CanSource(bus, db, full))
        with pytest.raises(EdgeValueError, match="stage 1 must have classes"):
            TractionDetector(models["single"], CanSource(bus, db, full), stage2=models["stage2"])
        partial = SignalMapping(features={k: v for k, v in full.features.items() if k != "yaw_rate_rads"},
                                outputs=full.outputs)
        with pytest.raises(EdgeValueError, match="yaw_rate_rads"):
            TractionDetector(models["single"], CanSource(bus, db, partial))
        no_state = SignalMapping(features=full.features, outputs={k: v for k, v in full.outputs.items() if k != "traction_state"})
        with pytest.raises(EdgeValueError, match="traction_state"):
            TractionDetector(models["single"], CanSource(bus, db, no_state))
        with open_traction_detector(models["stage1"], bus, full, stage2=models["stage2"], db=db) as app:
            assert app.two_stage and app.threshold == models["stage1"].manifest.raw["training"]["two_stage"]["threshold"]
            assert app.writer.fields == SLOT_FIELDS and app.rate_hz == 20.0
            det = app.step()   # nothing on the bus yet
            assert not det.valid and det.state_name == "UNKNOWN" and det.reason.startswith("no frame yet")
            assert np.isnan(det.probabilities).all()
        # the caller's models stay open after the app closes (it closes only what it loaded)
        for m in models.values():
            assert np.isfinite(np.asarray(m(np.zeros((1, 20, 29), np.float32)))).all()
    finally:
        bus.shutdown()


@pytest.mark.slow
def test_edge_run_traction_sim_command(tmp_path, can_root, monkeypatch, capsys):
    pytest.importorskip("matplotlib")
    from edge.cli import main

    monkeypatch.setenv("EDGE_SIM_CAN_DIR", can_root)
    png = tmp_path / "traction.png"
    assert main(["run", "traction", STAGE1, "--sim", "--scenario", "standstill", "--duration", "2.5", "--plot", str(png),
                 "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["two_stage"] and summary["cycles"] == 50 and summary["valid_cycles"] == 30
    assert summary["metrics"]["events_detected"] == 1
    assert png.stat().st_size > 10_000


def _restamped_stage1(bundle, out, version: str, threshold: float):
    """A copy of the stage-1 bundle with another model version and tuned threshold (same weights)."""
    import json
    import tarfile

    from edge.bundle import write_bundle

    with tarfile.open(bundle) as tar:
        files = {m.name: tar.extractfile(m).read() for m in tar.getmembers() if m.isfile()}
    manifest = json.loads(files.pop("manifest.json"))
    files.pop("manifest.sig", None)
    manifest["model"]["version"] = version
    manifest["training"]["two_stage"]["threshold"] = threshold
    return write_bundle(out, manifest, files)


WINDOW_CYCLES = 20   # the first frame arrives in cycle 1; the 20-sample window is full at cycle 20


@pytest.mark.slow
def test_hot_reload_of_stage_1_from_a_flash_target_takes_over_between_cycles_with_its_threshold(models, can_root, tmp_path):
    """`edge run traction DIR --stage2 B`: a stage 1 flashed mid-run takes over without an invalid
    cycle, and its tuned threshold becomes the detector's and the state machine's entry threshold."""
    from edge.deploy.flash import flash
    from hil_sim.clock import SimClock
    from tests.model_factory import wait_until_settled

    target = tmp_path / "fs-ecu"
    flash(STAGE1, target)
    old = models["stage1"].manifest.raw["training"]["two_stage"]["threshold"]
    new = round(0.8 * old, 4)
    v2 = _restamped_stage1(STAGE1, tmp_path / "traction_stage1_v2.edgebundle", "9.9.9", new)
    clock = SimClock()
    app = None
    with _powerover_ecu(clock, "reload", can_root) as ecu:
        try:
            with pytest.raises(EdgeValueError, match="stage 2"):  # a stage 1 alone cannot detect
                open_traction_detector(str(target), ecu.app_bus, ecu.mapping, db=ecu.db, clock=clock, backend="tflite")
            app = open_traction_detector(str(target), ecu.app_bus, ecu.mapping, stage2=STAGE2, db=ecu.db, clock=clock,
                                         backend="tflite", reload_options={"poll_interval_s": 0.05, "warmup_calls": 3})
            assert app.two_stage and app.threshold == old and app.state_machine.enter_threshold == old
            results, versions = [], []
            for k in range(60):
                if k == 30:
                    flash(v2, target)
                results.append(app.step())
                versions.append(app.reloader.version)
                if app.reloader.state == "loading":
                    wait_until_settled(app.reloader)
                clock.sleep(0.05)
            swaps = [k for k in range(1, len(versions)) if versions[k] != versions[k - 1]]
            assert len(swaps) == 1 and "9.9.9" in versions[swaps[0]] and 30 <= swaps[0] < 35, sorted(set(versions))
            assert app.stats.model_swaps == 1 and app.stats.as_dict()["model_swaps"] == 1
            assert app.threshold == new and app.state_machine.enter_threshold == new
            valid = np.array([d.valid for d in results])
            assert valid[WINDOW_CYCLES:].all() and not valid[:WINDOW_CYCLES].any()   # the swap cost no detection
        finally:
            if app is not None:
                app.close()
                app.close()



class OffsetInjectingSource(NanInjectingSource):
    """A real CanSource whose ``features()`` adds ``offset`` to one channel on chosen cycles."""

    def __init__(self, inner, channel, cycles, offset):
        super().__init__(inner, channel, cycles)
        self.offset = offset

    def features(self, out=None):
        values, stale = self.inner.features(out)
        if self.calls in self.cycles:
            values[self.index] += self.offset
        self.calls += 1
        return values, stale


@pytest.fixture(scope="module")
def enveloped_single(tmp_path_factory):
    """The shipped single-stage bundle with an envelope fitted as the export fits it
    (:func:`edge.runtime.envelope.fit_envelope` on training windows: the training grid's FS runs with
    their training noise seed), loaded with the INT8 TFLite artifact."""
    from edge.runtime.envelope import fit_envelope
    from hil_sim.scenarios.traction import TRAINING_GRID, simulate_runs, windows
    from tests.model_factory import reversioned_bundle

    grid = {k: TRAINING_GRID[k] for k in ("powerover", "lockup", "standstill")}
    x, _, _ = windows(simulate_runs(grid, noise_seed=1))
    rows = np.random.default_rng(0).choice(len(x), 1000, replace=False)
    record = fit_envelope(x[rows], source="test: FS training windows")

    def add(manifest):
        manifest["inputs"][0]["envelope"] = record
    path = reversioned_bundle(SINGLE, tmp_path_factory.mktemp("env") / "traction_gru.edgebundle", "9.9.9", edit=add)
    model = edge.runtime.load(path, backend="tflite", num_threads=1)
    yield model
    model.close()


@pytest.mark.slow
def test_a_21_sigma_roll_rate_is_out_of_envelope_never_an_event_flagged_and_counted(enveloped_single, can_root,
                                                                                    recording):
    from edge.drivers.can_source import CanSource
    from edge.runtime.envelope import envelope_of
    from hil_sim.clock import SimClock

    assert envelope_of(enveloped_single) is not None
    spec = enveloped_single.inputs[0]
    scale = spec.normalisation.scale[list(spec.feature_names).index("roll_rate_rads")]
    clock = SimClock()
    recorder = recording(enveloped_single)
    injected = range(30, 33)      # three samples of a roll rate 21 sigma of the training normalisation off
    with _powerover_ecu(clock, "envelope", can_root) as ecu:
        can_source = CanSource(ecu.app_bus, ecu.db, ecu.mapping, clock=clock, stale_after_s=0.125)
        app = TractionDetector(recorder, OffsetInjectingSource(can_source, "roll_rate_rads", injected, 21 * scale),
                               clock=clock)
        results = []
        for _ in range(80):
            results.append(app.step())
            clock.sleep(0.05)
        valid = np.array([d.valid for d in results])
        flagged = np.array([d.reason.startswith("input window outside the training envelope") for d in results])
        # every window holding an injected sample (cycles 30 … 32 + 19) is flagged and claims no state
        assert flagged[30:52].all() and not valid[30:52].any()
        assert all(results[k].state == 0 for k in range(30, 52))          # UNKNOWN, not an event
        assert valid[21:30].all() and valid[52:].mean() >= 0.9, [d.reason for d in results[52:]]
        assert app.stats.out_of_envelope == int(flagged.sum()) and app.stats.reasons["out of envelope"] == flagged.sum()
        assert len(recorder.calls) == int(valid.sum())                    # the model never saw those windows
        app.close()
