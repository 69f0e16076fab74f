"""Hot reload under edge.control's FixedRateLoop at 100 Hz: a flashed model takes over between cycles,
prepared entirely off the control thread; every failed check keeps the running model and says why.

Most runs use hil_sim's SimClock (deterministic simulated time; the reloader's background thread runs
in real time alongside), one uses the device clock. Nothing asserts wall-clock durations: that the swap
costs the control thread nothing is shown structurally (what ran on which thread, what the swap cycle
called, that the loop kept cycling while a load was stuck); benchmarks/reload_swap.py measures it."""

from __future__ import annotations

import os
import sys
import threading
import time

import numpy as np
import pytest

from edge.clock import MonotonicClock
from edge.control import FixedRateLoop
from edge.deploy.flash import flash
from edge.deploy.reload import CandidateRejected, ModelInterface, ModelReloader, probe_check
from edge.deploy.target import Target, TargetConfig
from edge.errors import OperationError
from hil_sim.clock import SimClock
from tests.deploy.conftest import make_bundle, physical, which_version

PERIOD_S = 0.01  # 100 Hz
WAIT_S = 60.0  # bounds a hang only


def _wait(predicate, what: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while not predicate():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.005)


@pytest.fixture
def installed(tmp_path, bundles):
    directory = tmp_path / "dev"
    flash(bundles["v1"], directory)
    return directory


def _features(mlps) -> np.ndarray:
    return (np.asarray(mlps["v1"].mean, np.float32) + 0.5)[None]


class Recorder:
    """A control step: update the reloader, infer, and note which model's answer each cycle got."""

    def __init__(self, reloader: ModelReloader, mlps, clock, at_cycle=None, action=None, stop_after_swap=20):
        self.reloader, self.mlps, self.clock = reloader, mlps, clock
        self.x = _features(mlps)
        self.refs = {k: physical(m, self.x) for k, m in mlps.items() if m.n_in == self.x.shape[-1]}
        self.outputs: list[str] = []
        self.swap_cycles: list[int] = []
        self.swap_calls: list[list[str]] = []
        self.at_cycle, self.action = at_cycle, action
        self.stop_after_swap = stop_after_swap
        self.loop: FixedRateLoop | None = None
        self.thread_name = None

    def _profiled_update(self):
        calls: list[str] = []

        def profile(frame, event, arg):
            if event == "call":
                calls.append(frame.f_code.co_name)
            elif event == "c_call":
                calls.append(getattr(arg, "__qualname__", getattr(arg, "__name__", "?")))

        model_before = self.reloader.model
        sys.setprofile(profile)
        try:
            model = self.reloader.update()
        finally:
            sys.setprofile(None)
        return model, model is not model_before, calls

    def __call__(self, tick):
        self.thread_name = threading.current_thread().name
        if self.at_cycle is not None and tick.index >= self.at_cycle:  # >=: a late loop skips indices
            self.at_cycle = None
            self.action()
        model, swapped, calls = self._profiled_update()
        if swapped:
            self.swap_cycles.append(len(self.outputs))
            self.swap_calls.append(calls)
        y = np.asarray(model(self.x), np.float64)
        self.outputs.append(next((k for k, r in self.refs.items() if np.allclose(y, r, atol=1e-4, rtol=1e-4)), "?"))
        if isinstance(self.clock, SimClock):
            self.clock.spend(0.002)  # the cycle's modelled compute time
        if self.swap_cycles and len(self.outputs) - self.swap_cycles[-1] >= self.stop_after_swap:
            self.loop.request_stop("seen enough cycles after the swap")


def _run(recorder: Recorder, clock, cycles: int = 200_000):
    loop = FixedRateLoop(PERIOD_S, clock=clock, name="test-control")
    recorder.loop = loop
    return loop.run(recorder, cycles=cycles, handle_signals=False)


HEAVY = {"read_bundle", "load", "_prepare", "probe_check", "bench_inputs", "close", "InferenceSession", "open", "read", "set",
         "sleep", "wait", "join", "acquire"}


def test_a_flashed_model_takes_over_between_cycles_of_a_100hz_loop(installed, bundles, mlps):
    clock = SimClock()
    flasher = threading.Thread(target=flash, args=(bundles["v2"], installed), name="flasher")
    with ModelReloader(installed, clock=clock, poll_interval_s=0.05, warmup_calls=5) as reloader:
        old = reloader.model
        recorder = Recorder(reloader, mlps, clock, at_cycle=10, action=flasher.start)
        stats = _run(recorder, clock)
        flasher.join()
        new = reloader.model
        # One switch, at a cycle boundary: every cycle got one model's answer, v1 up to the swap, v2 after.
        k = recorder.swap_cycles[0]
        assert recorder.swap_cycles == [k] and k > 10
        assert recorder.outputs == ["v1"] * k + ["v2"] * (len(recorder.outputs) - k)
        assert stats.overruns == 0 and stats.missed_cycles == 0
        # The swap cycle's update() only swapped pointers: no loading, closing, file access or waiting.
        calls = recorder.swap_calls[0]
        assert not HEAVY & set(calls), calls
        assert len(calls) < 16, " ".join(calls)  # a readlink and a pointer swap under a non-blocking lock
        # Everything heavy ran on the reloader's thread, and the new model was warm before it took over.
        _wait(lambda: reloader.events[-1].kind == "swapped", "the reloader's thread to report the swap")
        kinds = [(e.kind, e.thread) for e in reloader.events]
        assert [k for k, _ in kinds] == ["ready", "loading", "ready", "swapped"]
        assert all(t == "edge-model-reload" for k_, t in kinds[1:]) and recorder.thread_name == "MainThread"
        ready = reloader.events[2]
        assert set(ready.timings_s) == {"verify", "load", "interface", "warmup", "probe"} and "probe of 8 samples" in ready.message
        assert new.calls >= 5 + 8 + 20
        assert reloader.version == Target(installed).current_id() and reloader.swaps == 1
        _wait(lambda: old.backend is None, "the old model to be closed by the reloader's thread")


def test_the_loop_keeps_its_rate_while_a_load_is_stuck(installed, bundles, mlps):
    """A candidate whose load blocks (a slow SD card, a hung delegate) holds up only the background thread."""
    import edge.runtime as rt

    release = threading.Event()
    entered = threading.Event()

    def slow_loader(bundle):
        if bundle.manifest.version == "2.0.0":  # not the start-up load of v1
            entered.set()
            release.wait(WAIT_S)
        return rt.load(bundle, backend="onnx")

    clock = SimClock()
    reloader = ModelReloader(installed, clock=clock, poll_interval_s=0.0, loader=slow_loader)
    try:
        flash(bundles["v2"], installed)
        recorder = Recorder(reloader, mlps, clock)
        reloader.update()
        _wait(entered.is_set, "the background load to start")
        stats = _run(recorder, clock, cycles=500)
        assert stats.cycles == 500 and stats.overruns == 0 and reloader.state == "loading"
        assert recorder.outputs == ["v1"] * 500
        release.set()
        _wait(lambda: reloader.state == "ready", "the candidate")
        recorder2 = Recorder(reloader, mlps, clock, stop_after_swap=3)
        _run(recorder2, clock, cycles=10)
        assert recorder2.swap_cycles == [0] and recorder2.outputs[0] == "v2"
    finally:
        release.set()
        reloader.close()


def test_a_real_time_100hz_loop_with_a_reload(installed, bundles, mlps):
    """The same on the device clock: the loop runs at 100 Hz while v2 is flashed and swapped in."""
    clock = MonotonicClock()
    flasher = threading.Thread(target=flash, args=(bundles["v2"], installed), name="flasher")
    with ModelReloader(installed, clock=clock, poll_interval_s=0.02) as reloader:
        recorder = Recorder(reloader, mlps, clock, at_cycle=5, action=flasher.start, stop_after_swap=10)
        _run(recorder, clock, cycles=int(WAIT_S / PERIOD_S))
        flasher.join()
    k = recorder.swap_cycles[0]
    assert recorder.outputs == ["v1"] * k + ["v2"] * (len(recorder.outputs) - k) and len(recorder.swap_cycles) == 1
    assert not HEAVY & set(recorder.swap_calls[0])


def _rejected(installed, bundle, mlps, **options) -> ModelReloader:
    clock = SimClock()
    reloader = ModelReloader(installed, clock=clock, poll_interval_s=0.0, **options)
    old = reloader.model
    if bundle is not None:
        flash(bundle, installed)
    reloader.update()
    _wait(lambda: reloader.last_rejection is not None or reloader.state == "ready", "the verdict")
    recorder = Recorder(reloader, mlps, clock)
    _run(recorder, clock, cycles=20)
    assert reloader.model is old and recorder.outputs == ["v1"] * 20 and reloader.swaps == 0
    assert reloader.version.startswith("0001-")
    return reloader


def test_a_model_with_other_inputs_is_refused(installed, bundles, mlps):
    with _rejected(installed, bundles["wide"], mlps) as r:
        assert r.last_rejection.step == "interface"
        assert "input 'features': shape [1, 6] needed, the model has [1, 7]" in r.last_rejection.message
        assert "kept 0001-test_mlp-1.0.0" in r.last_rejection.message


def test_a_model_failing_its_parity_self_test_is_refused(installed, bundles, mlps):
    with _rejected(installed, bundles["bad_parity"], mlps) as r:
        assert r.last_rejection.step == "probe" and "parity self-test failed" in r.last_rejection.message


def test_a_bundle_without_probe_is_refused_unless_allowed(installed, bundles, mlps):
    with _rejected(installed, bundles["no_probe"], mlps) as r:
        assert r.last_rejection.step == "probe" and "carries no probe" in r.last_rejection.message
    with ModelReloader(installed, clock=SimClock(), poll_interval_s=0.0, require_probe=False) as r:
        r.update()  # the current version (no_probe) is checked anew by this reloader at start-up
        assert which_version(r.model, mlps) == "v2"


def test_an_unsigned_model_is_refused_where_the_target_requires_signatures(installed, bundles, keys, mlps, tmp_path):
    target = Target(installed)
    with ModelReloader(installed, clock=SimClock(), poll_interval_s=0.0) as first:
        target.write_config(TargetConfig(require_signature=True, trusted_keys=[keys["trusted_hex"]]))
        data = bundles["v2"].read_bytes()  # installed behind edge flash's back, as a copy by hand would
        import hashlib
        import io

        target.install(io.BytesIO(data), len(data), hashlib.sha256(data).hexdigest(), {"name": "x", "version": "2"})
        first.update()
        _wait(lambda: first.last_rejection is not None, "the verdict")
        # the message's own words: the tmp path in it contains the test's name, "unsigned" included
        assert first.last_rejection.step == "verify"
        assert "bundle is unsigned, but this device requires a signature" in first.last_rejection.message
        assert which_version(first.model, mlps) == "v1"


def test_a_corrupted_install_is_refused(installed, bundles, mlps):
    with ModelReloader(installed, clock=SimClock(), poll_interval_s=0.0) as r:
        flash(bundles["v2"], installed)
        path = Target(installed).current_bundle_path()
        data = bytearray(open(path, "rb").read())
        data[len(data) // 2] ^= 0xFF  # a flipped bit on the SD card
        with open(path, "wb") as fh:
            fh.write(data)
        r.update()
        _wait(lambda: r.last_rejection is not None, "the verdict")
        assert r.last_rejection.step == "verify" and which_version(r.model, mlps) == "v1"


def test_rollback_is_picked_up_like_any_new_version(installed, bundles, mlps):
    clock = SimClock()
    with ModelReloader(installed, clock=clock, poll_interval_s=0.0) as r:
        flash(bundles["v2"], installed)
        r.update()
        _wait(lambda: r.state == "ready", "v2")
        assert which_version(r.update(), mlps) == "v2"
        Target(installed).rollback()
        r.update()
        _wait(lambda: r.state == "ready", "v1 again")
        assert which_version(r.update(), mlps) == "v1"
        assert [e.kind for e in r.events].count("swapped") >= 1 and r.swaps == 2


def test_a_newer_version_supersedes_one_being_checked(installed, bundles, mlps):
    import edge.runtime as rt

    gate = threading.Event()
    entered = threading.Event()

    def loader(bundle):
        if bundle.manifest.version == "2.0.0":
            entered.set()
            gate.wait(WAIT_S)
        return rt.load(bundle, backend="onnx")

    with ModelReloader(installed, clock=SimClock(), poll_interval_s=0.0, loader=loader) as r:
        flash(bundles["v2"], installed)
        r.update()
        _wait(entered.is_set, "v2's load")
        flash(bundles["v3"], installed)
        r.update()
        gate.set()
        _wait(lambda: r.state == "ready", "v3")
        assert which_version(r.update(), mlps) == "v3"
        assert "superseded" in [e.kind for e in r.events]


def test_watching_a_single_bundle_file(tmp_path, mlps):
    path = make_bundle(tmp_path / "model.edgebundle", mlps["v1"], "1.0.0")
    with ModelReloader(path, clock=SimClock(), poll_interval_s=0.0) as r:
        assert which_version(r.model, mlps) == "v1"
        make_bundle(path, mlps["v2"], "2.0.0")  # write_bundle replaces the file atomically
        r.update()
        _wait(lambda: r.state == "ready", "the rewritten file")
        assert which_version(r.update(), mlps) == "v2"


def test_start_up_checks_the_current_model_too(tmp_path, bundles):
    d = tmp_path / "dev"
    flash(bundles["bad_parity"], d)
    with pytest.raises(CandidateRejected, match="probe: parity self-test failed"):
        ModelReloader(d)
    with pytest.raises(OperationError, match="nothing is installed"):
        (tmp_path / "empty").mkdir()
        ModelReloader(tmp_path / "empty")


def test_interface_and_probe_checks_directly(bundles, mlps):
    import edge.runtime as rt

    with rt.load(bundles["v1"], backend="onnx") as a, rt.load(bundles["wide"], backend="onnx") as b:
        need = ModelInterface.of(a)
        assert need.problems(a) == []
        assert any("shape [1, 6] needed" in p for p in need.problems(b))
        result = probe_check(a)
        assert result.passed and result.artifact == "model.onnx" and result.samples == 8
        assert result.max_abs_error["state"] < 1e-4
    with rt.load(bundles["bad_parity"], backend="onnx") as c:
        assert not probe_check(c).passed


def test_close_is_safe_twice_and_closes_every_model(installed):
    r = ModelReloader(installed, clock=SimClock())
    model = r.model
    r.close()
    r.close()
    assert model.backend is None and r.model is None


def test_the_background_thread_prepares_just_below_a_real_time_control_thread(installed, bundles):
    """No priority inversion over the GIL: with a SCHED_FIFO control thread the preparation runs at SCHED_FIFO 1."""
    import edge.runtime as rt

    seen = {}

    def loader(bundle):
        if bundle.manifest.version == "2.0.0":
            seen["policy"], seen["priority"] = os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
        return rt.load(bundle, backend="onnx")

    result = {}

    def control_thread():
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(20))
        except PermissionError:
            result["skip"] = True
            return
        try:
            with ModelReloader(installed, clock=SimClock(), poll_interval_s=0.0, loader=loader) as r:
                flash(bundles["v2"], installed)
                r.update()
                _wait(lambda: r.state == "ready", "v2")
                r.update()
                _wait(lambda: r.events[-1].kind == "swapped", "the swap report")
                result["note"] = r.worker_priority_note
                worker = r._thread.native_id
                _wait(lambda: os.sched_getscheduler(worker) == os.SCHED_OTHER, "the background thread back at normal priority")
                result["after"] = os.sched_getscheduler(worker)
                # ...and so is every thread the backend started while it prepared (onnxruntime's pool)
                result["fifo_threads"] = [int(t) for t in os.listdir("/proc/self/task")
                                          if os.sched_getscheduler(int(t)) == os.SCHED_FIFO]
                result["me"] = threading.get_native_id()
        finally:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))

    t = threading.Thread(target=control_thread)
    t.start()
    t.join(WAIT_S)
    if result.get("skip"):
        pytest.skip("SCHED_FIFO is not permitted here")
    assert seen == {"policy": os.SCHED_FIFO, "priority": 1}
    assert result["note"] == "SCHED_FIFO 1 while preparing (control thread: 20)"
    assert result["after"] == os.SCHED_OTHER  # back to normal once the work is done
    assert result["fifo_threads"] == [result["me"]]
