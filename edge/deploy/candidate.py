"""A candidate model for hot reload, taken through the five steps of :mod:`edge.deploy.reload`: verify the
bundle, load it, check its interface, warm it up, replay its probe. Each step raises
:class:`CandidateRejected` naming itself; the reloader's background thread runs them, off the control path.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from edge.bundle import Bundle, read_bundle
from edge.deploy.interface import ModelInterface
from edge.deploy.probe import ProbeResult, probe_check
from edge.errors import EdgeError, EdgeValueError

_perf = time.perf_counter  # step durations of the background work (wall time, for the events)


class CandidateRejected(EdgeValueError):
    """A new model failed one of the steps; ``step`` names it, the message says why."""

    def __init__(self, step: str, message: str):
        super().__init__(f"{step}: {message}")
        self.step = step
        self.reason = message


@dataclass
class Candidate:
    version: str
    model: Any
    timings_s: dict[str, float]
    probe: ProbeResult | None


def verify_candidate(path: Path, target_keys: Callable[[], list[Any] | None], extra_keys: list[Any] | None) -> Bundle:
    """Step 1: read the bundle, checking every hash and the signatures the target (``target_keys()``) and
    the app (``extra_keys``) require."""
    try:
        bundle = read_bundle(path, trusted_keys=target_keys())
        if extra_keys is not None:
            read_bundle(path, trusted_keys=extra_keys)
    except (EdgeError, OSError) as exc:
        raise CandidateRejected("verify", str(exc)) from exc
    return bundle


def load_candidate(bundle: Bundle, loader: Callable[[Bundle], Any] | None, load_options: dict[str, Any]) -> Any:
    """Step 2: ``loader(bundle)``, else :func:`edge.runtime.load` with ``load_options``. Threads the backend
    starts do not keep this thread's real-time priority."""
    threads_before = _thread_ids()
    try:
        if loader is not None:
            return loader(bundle)
        from edge.runtime import load

        return load(bundle, **load_options)
    except (EdgeError, OSError) as exc:
        raise CandidateRejected("load", str(exc)) from exc
    finally:
        _demote_new_threads(threads_before)


def check_candidate(model: Any, required: ModelInterface | None, warmup_calls: int, require_probe: bool,
                    timings: dict[str, float]) -> ProbeResult | None:
    """Steps 3-5 on a loaded model: interface, warm-up, probe (each step's duration goes into ``timings``).
    Returns the probe's result (None when the bundle has none and none is required)."""
    t = _perf()
    if required is not None:
        problems = required.problems(model)
        if problems:
            raise CandidateRejected("interface", "; ".join(problems))
    timings["interface"] = _perf() - t
    t = _perf()
    try:
        from edge.runtime.bench import bench_inputs

        inputs = bench_inputs(model, count=max(1, warmup_calls))
        for x in inputs[:warmup_calls]:
            model(*x)
    except EdgeError as exc:
        raise CandidateRejected("warmup", str(exc)) from exc
    timings["warmup"] = _perf() - t
    t = _perf()
    probe = None
    try:
        probe = probe_check(model)
    except EdgeValueError as exc:
        if require_probe or getattr(model, "bundle", None) is not None and model.bundle.manifest.probe_file:
            raise CandidateRejected("probe", str(exc)) from exc
    if probe is not None and not probe.passed:
        raise CandidateRejected("probe", f"parity self-test failed: {probe}")
    timings["probe"] = _perf() - t
    return probe


def _thread_ids() -> set[int]:
    try:
        return {int(t) for t in os.listdir("/proc/self/task")}
    except OSError:  # not Linux
        return set()


def _demote_new_threads(before: set[int]) -> None:
    """Threads a backend started (an inference thread pool) inherit the real-time priority this thread
    may hold while preparing; they go back to normal, so the boost never outlives the preparation."""
    if not before or not hasattr(os, "sched_getscheduler"):
        return
    for tid in _thread_ids() - before:
        try:
            if os.sched_getscheduler(tid) in (os.SCHED_FIFO, os.SCHED_RR):
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            pass  # it ended meanwhile
