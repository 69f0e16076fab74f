"""Hot model reload: a newly flashed model takes over between control cycles, or the old one stays.

A :class:`ModelReloader` watches a target directory (the ``current`` link that ``edge flash``
switches) or a single bundle file. The control loop calls :meth:`ModelReloader.update` once per cycle,
between its reads and its actuation, and uses the model it returns; ``update`` is a rate-limited
``readlink`` plus a pointer swap and never waits for anything.

When the watched version changes, a background thread prepares a candidate, off the control path:

1. **verify** — read the bundle, check every hash, and the signature when the target's
   ``edge-target.json`` requires one (plus any ``trusted_keys`` given here);
2. **load** — with the same backend choices as the running model (``backend``, ``precision``,
   ``allow_cpu_fallback``, ``delegate_loader``...);
3. **interface** — its inputs and outputs must match what the app needs (:class:`ModelInterface`:
   names, shapes, feature names, units, class labels; by default those of the first model);
4. **warm-up** — a few inferences, so the first control cycle on the new model is not its slowest;
5. **probe** — the parity self-test: the bundle's ``probe.npz`` inputs must reproduce the outputs the
   same artifact gave at export, within the probe's tolerance (:func:`probe_check`).

Only a candidate that passes all five becomes *ready*; the next ``update`` makes it the model and
hands the old one back to the background thread to be closed. On any failure the running model stays,
the version is not retried until it changes again, and :attr:`ModelReloader.last_rejection` (and the
``edge.deploy`` log, and ``on_event``) say which step failed and why.

Priority: the background thread holds Python's GIL while it works, and a real-time control thread
that wakes up must get the GIL back from it. If the background thread ran at normal priority, any
ordinary process on the machine could preempt it *while it holds the GIL*, and the control thread
would wait (a priority inversion; measured at tens of ms on a loaded machine). So when the thread
calling :meth:`ModelReloader.update` runs SCHED_FIFO or SCHED_RR, the background thread prepares each
candidate at SCHED_FIFO priority ``worker_rt_priority`` (default 1, the lowest real-time level, below
the control thread), and returns to normal priority afterwards.

Example (inside a 100 Hz control step)::

    reloader = ModelReloader("/home/pi/edge-models")        # loads and checks `current` now
    def step(tick):
        model = reloader.update()                            # the newest passing model; never blocks
        motor.value = controller(model(features()))
    FixedRateLoop(0.01, step, safe_action=motor.stop).run()
    reloader.close()
"""

from __future__ import annotations

import collections
import logging
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

from edge.bundle import Bundle
from edge.clock import Clock, MonotonicClock
from edge.deploy.candidate import Candidate, CandidateRejected, check_candidate, load_candidate, verify_candidate
from edge.deploy.interface import ModelInterface, TensorNeed
from edge.deploy.probe import ProbeResult, probe_check
from edge.deploy.target import BUNDLE_FILE, CURRENT_LINK, VERSIONS_DIR, Target
from edge.errors import EdgeValueError, OperationError
from edge.lifecycle import Closing

# The candidate's steps, ModelInterface and probe_check live in edge.deploy.candidate / .interface / .probe;
# their old home keeps them importable from here.
__all__ = ["Candidate", "CandidateRejected", "ModelInterface", "ModelReloader", "ProbeResult", "ReloadEvent",
           "TensorNeed", "probe_check"]

log = logging.getLogger("edge.deploy")


@dataclass(frozen=True)
class ReloadEvent:
    """Something the reloader did. ``kind``: loading, ready, rejected, superseded, swapped, error."""

    kind: str
    version: str
    message: str
    at_s: float
    step: str | None = None
    timings_s: dict[str, float] = field(default_factory=dict)
    thread: str = ""

    def __str__(self) -> str:
        return f"{self.kind} {self.version}: {self.message}"


# --------------------------------------------------------------------------------------------------
# The reloader
# --------------------------------------------------------------------------------------------------


class ModelReloader(Closing):
    """Keeps the newest model that passes every check, swapping it in between control cycles.

    ``watch``: a target directory (``edge flash --target DIR``) or a bundle file. ``model``: the model
    already running (else the current one is loaded and checked now, blocking, at start-up).
    ``required``: the :class:`ModelInterface` the app needs (default: the first model's).
    ``backend``/``precision``/``num_threads``/``allow_cpu_fallback``/``delegate_loader``: as
    :func:`edge.runtime.load`. ``trusted_keys``: signatures required here in addition to the target's
    own policy. ``require_probe``: reject bundles without a probe (default True).
    ``warmup_calls``: inferences before a candidate is ready. ``poll_interval_s``: how often
    ``update`` looks at the watch (clock seconds). ``on_event``: called with each
    :class:`ReloadEvent`, from the background thread (the start-up load's, from the constructor).
    ``loader``: replaces ``edge.runtime.load`` (``loader(bundle) -> Model``). ``worker_rt_priority``: the
    SCHED_FIFO priority the background thread prepares at when the control thread is real-time (None:
    never; see the module docstring).
    ``worker_poll_s``: how often the background thread looks for work; the control thread never
    signals it (a signal takes a lock), it only sets attributes.

    Threads: the control thread calls :meth:`update` (or :meth:`poll` and :meth:`swap_if_ready`);
    one background thread, started here, does all loading, checking and closing. :meth:`close`
    stops it within ``timeout`` and closes every model the reloader holds, the running one included.
    """

    def __init__(self, watch: str | os.PathLike, model: Any = None, *, required: ModelInterface | None = None,
                 backend: str = "auto", precision: str | None = None, num_threads: int | None = None,
                 allow_cpu_fallback: bool = False, delegate_loader: Callable[[], Any] | None = None,
                 trusted_keys: Iterable[Any] | None = None, require_probe: bool = True, warmup_calls: int = 10,
                 poll_interval_s: float = 0.25, clock: Clock | None = None,
                 on_event: Callable[[ReloadEvent], Any] | None = None,
                 loader: Callable[[Bundle], Any] | None = None, worker_rt_priority: int | None = 1,
                 worker_poll_s: float = 0.02, history: int = 64):
        self._thread: threading.Thread | None = None
        self._model = None
        self.watch = Path(watch).expanduser()
        self.clock = clock if clock is not None else MonotonicClock()
        self.poll_interval_s = float(poll_interval_s)
        self.require_probe = bool(require_probe)
        self.warmup_calls = int(warmup_calls)
        self.on_event = on_event
        self.worker_rt_priority = worker_rt_priority
        self.worker_poll_s = float(worker_poll_s)
        self._control_tid: int | None = None  # the native id of the thread that calls update()/poll()
        self.worker_priority_note = "normal (the control thread has not polled yet)"
        self._extra_keys = list(trusted_keys) if trusted_keys is not None else None
        self._load_options = dict(backend=backend, precision=precision, num_threads=num_threads,
                                  allow_cpu_fallback=allow_cpu_fallback, delegate_loader=delegate_loader)
        self._loader = loader
        self.events: collections.deque[ReloadEvent] = collections.deque(maxlen=history)
        self.last_rejection: ReloadEvent | None = None
        self.swaps = 0
        self._is_target = self.watch.is_dir()
        self._link = os.fspath(self.watch / CURRENT_LINK) if self._is_target else os.fspath(self.watch)
        if not self._is_target and not self.watch.exists():
            raise EdgeValueError(f"{self.watch}: expected a target directory (edge flash --target) or a bundle file; "
                                 "it does not exist")
        self._handoff = threading.Lock()  # held only for pointer swaps, never while loading
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._request: tuple[str, Path] | None = None
        self._ready: Candidate | None = None
        self._retired: list[Any] = []
        self._swapped: list[tuple[str, float]] = []
        self._next_poll_s = float("-inf")
        key = self._read_key()
        if key is None:
            raise OperationError(f"{self.watch}: nothing is installed (no {CURRENT_LINK} link); flash a bundle first")
        self._seen_key = key
        self.version = self._version_of(key)
        if model is None:
            self.required = required
            cand = self._prepare(self.version, self._bundle_path(key))  # start-up: allowed to block
            model = cand.model
            self._emit("ready", self.version, f"loaded at start-up: {model.selection}" +
                       (f"; {cand.probe}" if cand.probe else ""), timings=cand.timings_s)
        self._model = model
        self.required = required if required is not None else ModelInterface.of(model)
        self._thread = threading.Thread(target=self._worker, name="edge-model-reload", daemon=True)
        self._thread.start()

    # -- the control thread's side ----------------------------------------------------------------

    @property
    def model(self) -> Any:
        """The model to use now (changes only in :meth:`swap_if_ready`)."""
        return self._model

    @property
    def state(self) -> str:
        """``"ready"`` (a checked candidate waits), ``"loading"`` or ``"idle"``."""
        if self._ready is not None:
            return "ready"
        return "loading" if self._request is not None or self._busy else "idle"

    _busy = False

    def poll(self) -> bool:
        """Look at the watch (at most every ``poll_interval_s``) and hand a change to the background
        thread. Returns True when a change was seen now. Never blocks."""
        if self._control_tid is None:
            self._control_tid = threading.get_native_id()
        now = self.clock.now()
        if now < self._next_poll_s:
            return False
        self._next_poll_s = now + self.poll_interval_s
        try:
            key = self._read_key()
        except OSError:
            return False  # a half-made change (rename in flight, dir being replaced): look again next time
        if key is None or key == self._seen_key:
            return False
        self._seen_key = key
        self._request = (self._version_of(key), self._bundle_path(key))  # picked up within worker_poll_s
        return True

    def swap_if_ready(self) -> Any | None:
        """If a checked candidate is ready, make it the model and return it; else None. Never blocks:
        when the background thread holds the handoff for its few instructions, the swap waits a cycle."""
        if self._ready is None or not self._handoff.acquire(blocking=False):
            return None
        try:
            cand, self._ready = self._ready, None
            if cand is None:
                return None
            old, self._model = self._model, cand.model
            self.version = cand.version
            self._retired.append(old)
            self._swapped.append((cand.version, self.clock.now()))
            self.swaps += 1
        finally:
            self._handoff.release()
        # No wake-up call: an Event.set() takes a lock the background thread may hold. It finds the old
        # model within worker_poll_s, closes it and reports the swap.
        return cand.model

    def update(self) -> Any:
        """:meth:`poll` then :meth:`swap_if_ready`; returns the model to use this cycle."""
        self.poll()
        self.swap_if_ready()
        return self._model

    # -- watching ---------------------------------------------------------------------------------

    def _read_key(self) -> str | None:
        # One system call on a precomputed string: this runs on the control thread.
        if self._is_target:
            try:
                return os.readlink(self._link)
            except FileNotFoundError:
                return None
        st = os.stat(self._link)
        return f"{st.st_dev}:{st.st_ino}:{st.st_size}:{st.st_mtime_ns}"

    def _version_of(self, key: str) -> str:
        if self._is_target:
            return os.path.basename(key.rstrip("/"))
        return f"{self.watch.name}@{key.rsplit(':', 1)[-1]}"

    def _bundle_path(self, key: str) -> Path:
        if self._is_target:  # the version directory itself, so a later switch cannot change what is read
            return self.watch / VERSIONS_DIR / self._version_of(key) / BUNDLE_FILE
        return self.watch

    # -- the background thread's side -------------------------------------------------------------

    def _trusted_keys(self) -> list[Any] | None:
        keys = None
        if self._is_target:
            config = Target(self.watch).config()
            if config.require_signature:
                keys = list(config.trusted_keys)
        return keys

    def _prepare(self, version: str, path: Path) -> Candidate:
        """Steps 1-5 of the module docstring (:mod:`edge.deploy.candidate`); raises :class:`CandidateRejected`."""
        timings: dict[str, float] = {}
        t = time.perf_counter()
        bundle = verify_candidate(path, self._trusted_keys, self._extra_keys)
        timings["verify"] = time.perf_counter() - t
        t = time.perf_counter()
        model = load_candidate(bundle, self._loader, self._load_options)
        timings["load"] = time.perf_counter() - t
        try:
            probe = check_candidate(model, self.required, self.warmup_calls, self.require_probe, timings)
        except BaseException:
            model.close()
            raise
        return Candidate(version, model, timings, probe)

    def _worker(self) -> None:
        # A thread inherits its creator's policy: one started by a real-time control thread would
        # compete with it at its own priority. Idle at normal priority; work just below it.
        if hasattr(os, "sched_getscheduler") and os.sched_getscheduler(0) in (os.SCHED_FIFO, os.SCHED_RR):
            try:
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            except OSError:  # pragma: no cover - lowering one's own priority is always allowed
                pass
        while not self._stop.is_set():
            self._wake.wait(self.worker_poll_s)
            self._wake.clear()
            if self._stop.is_set():
                break
            if not self._retired and not self._swapped and self._request is None:
                continue
            restore = self._match_control_priority()  # for closing the old model too: it holds the GIL
            try:
                self._close_retired()
                self._serve_request()
            finally:
                if restore is not None:
                    restore()
        self._close_retired()

    def _serve_request(self) -> None:
        request, self._request = self._request, None
        if request is None:
            return
        version, path = request
        self._busy = True
        try:
            self._emit("loading", version, f"preparing {path}")
            try:
                cand = self._prepare(version, path)
            except CandidateRejected as exc:
                self._emit("rejected", version, f"kept {self.version}: {exc.step} failed: {exc.reason}", step=exc.step)
                return
            except Exception as exc:  # never let the worker die; the running model stays
                log.exception("edge.deploy: preparing %s failed unexpectedly", version)
                self._emit("error", version, f"kept {self.version}: unexpected {type(exc).__name__}: {exc}")
                return
            if self._stop.is_set():
                cand.model.close()
                return
            if self._request is not None:  # a newer version arrived meanwhile: it wins
                cand.model.close()
                self._emit("superseded", version, "a newer version was installed while this one was checked")
                self._wake.set()
                return
            with self._handoff:
                stale, self._ready = self._ready, cand
            if stale is not None:
                stale.model.close()
            self._emit("ready", version, f"{cand.model.selection}" + (f"; {cand.probe}" if cand.probe else ""),
                       timings=cand.timings_s)
        finally:
            self._busy = False

    def _close_retired(self) -> None:
        with self._handoff:
            retired, self._retired = self._retired, []
            swapped, self._swapped = self._swapped, []
        for version, at_s in swapped:
            self._emit("swapped", version, "now the running model", at_s=at_s)
        for m in retired:
            try:
                m.close()
            except Exception:  # pragma: no cover - closing a backend should not fail
                log.exception("edge.deploy: closing a retired model failed")

    def _match_control_priority(self) -> Callable[[], None] | None:
        """If the control thread is real-time, run this thread at SCHED_FIFO just below it; returns the undo."""
        tid = self._control_tid
        if self.worker_rt_priority is None:
            self.worker_priority_note = "normal (worker_rt_priority=None)"
            return None
        if tid is None or not hasattr(os, "sched_getscheduler"):
            return None
        try:
            policy = os.sched_getscheduler(tid)
            if policy not in (os.SCHED_FIFO, os.SCHED_RR):
                self.worker_priority_note = "normal (the control thread is not real-time)"
                return None
            control = os.sched_getparam(tid).sched_priority
            mine = min(int(self.worker_rt_priority), control - 1)
            if mine < os.sched_get_priority_min(os.SCHED_FIFO):
                self.worker_priority_note = (f"normal (the control thread's SCHED_FIFO {control} leaves no level "
                                             "below it)")
                return None
            old_policy, old_param = os.sched_getscheduler(0), os.sched_getparam(0)
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(mine))  # pid 0: this thread only (Linux)
        except OSError as exc:
            self.worker_priority_note = f"normal (SCHED_FIFO refused: {exc})"
            return None
        self.worker_priority_note = f"SCHED_FIFO {mine} while preparing (control thread: {control})"

        def undo() -> None:
            try:
                os.sched_setscheduler(0, old_policy, old_param)
            except OSError:  # pragma: no cover - lowering one's own priority is always allowed
                pass

        return undo

    def _emit(self, kind: str, version: str, message: str, step: str | None = None,
              timings: dict[str, float] | None = None, at_s: float | None = None) -> None:
        event = ReloadEvent(kind, version, message, self.clock.now() if at_s is None else at_s, step,
                            dict(timings or {}), threading.current_thread().name)
        self.events.append(event)
        if kind in ("rejected", "error"):
            self.last_rejection = event
            log.warning("edge.deploy: %s", event)
        else:
            log.info("edge.deploy: %s", event)
        if self.on_event is not None:
            try:
                self.on_event(event)
            except Exception:
                log.exception("edge.deploy: on_event callback failed")

    # -- lifecycle --------------------------------------------------------------------------------

    def close(self, timeout: float = 5.0) -> None:
        """Stop the background thread (joined within ``timeout`` s) and close every model held. Safe twice."""
        thread, self._thread = self._thread, None
        if thread is not None:
            self._stop.set()
            self._wake.set()
            thread.join(timeout)
        with self._handoff:
            ready, self._ready = self._ready, None
            retired, self._retired = self._retired, []
            model, self._model = self._model, None
        for m in [*(r for r in retired), *([ready.model] if ready else []), *([model] if model is not None else [])]:
            try:
                m.close()
            except Exception:  # pragma: no cover
                log.exception("edge.deploy: closing a model failed")

    def __repr__(self) -> str:
        return f"<ModelReloader {self.watch} running {self.version} ({self.state}, {self.swaps} swaps)>"


def open_model(bundle: Any, *, backend: str = "auto", precision: str | None = None, clock: Any = None,
               num_threads: int = 1, **reload_options: Any) -> tuple[Any, "ModelReloader | None"]:
    """What an app runs from ``bundle``: a flash target directory gives a :class:`ModelReloader` over it
    (hot reload: ``reload_options`` go to it) and its current model; a bundle path gives the loaded
    model; anything else is taken as a loaded model. Returns ``(model, reloader or None)``; the caller
    owns both."""
    if isinstance(bundle, (str, os.PathLike)) and os.path.isdir(bundle):
        reloader = ModelReloader(bundle, backend=backend, precision=precision, num_threads=num_threads, clock=clock,
                                 **reload_options)
        return reloader.model, reloader
    if isinstance(bundle, (str, os.PathLike)):
        from edge.runtime import load

        return load(bundle, backend=backend, precision=precision, num_threads=num_threads), None
    return bundle, None
