"""Best-effort real-time setup for the control thread: SCHED_FIFO, CPU affinity, locked memory, frozen GC.

Each measure is optional and is tried only when asked for. When the system refuses one (no
CAP_SYS_NICE, no RLIMIT_MEMLOCK, not Linux) it is reported once per process through the
``edge.control`` logger and in the returned :class:`RealtimeReport`, never raised and never silent.

Example::

    report = apply_realtime(RealtimeOptions(fifo_priority=50, cpus={1}, lock_memory=True, freeze_gc=True))
    print(report)           # what took effect and what did not, and why
    ...; report.undo()      # restores the scheduler, affinity and GC (memory stays locked)
"""

from __future__ import annotations

import gc
import logging
import os
import sys
from dataclasses import dataclass, field

__all__ = ["RealtimeOptions", "RealtimeReport", "apply_realtime"]

log = logging.getLogger("edge.control")
_already_said: set[str] = set()


def _say_once(message: str) -> None:
    if message not in _already_said:
        _already_said.add(message)
        log.warning(message)


@dataclass(frozen=True)
class RealtimeOptions:
    """What to ask of the system for the control thread.

    ``fifo_priority``: 1..99 for SCHED_FIFO (None: leave the scheduler alone); needs root or
    CAP_SYS_NICE (``setcap cap_sys_nice+ep`` on the interpreter, or an rtprio limit).
    ``cpus``: CPU indices to pin to, e.g. ``{3}`` to keep the control loop off the inference core.
    ``lock_memory``: ``mlockall(MCL_CURRENT | MCL_FUTURE)`` so no page fault stalls a cycle.
    ``freeze_gc``: collect once, then ``gc.freeze()`` so later collections do not walk the long-lived
    objects built at start-up (the loop still collects its own garbage).
    """

    fifo_priority: int | None = None
    cpus: frozenset[int] | set[int] | tuple[int, ...] | None = None
    lock_memory: bool = False
    freeze_gc: bool = False


@dataclass
class RealtimeReport:
    """What :func:`apply_realtime` achieved: ``applied`` and ``refused`` (each a list of sentences)."""

    applied: list[str] = field(default_factory=list)
    refused: list[str] = field(default_factory=list)
    _undo: list = field(default_factory=list, repr=False)

    def undo(self) -> None:
        """Restore scheduler, affinity and GC state (locked memory stays locked). Safe to call twice."""
        while self._undo:
            fn = self._undo.pop()
            try:
                fn()
            except OSError as exc:  # pragma: no cover - restoring what we were allowed to set
                log.debug("realtime undo failed: %s", exc)

    def __str__(self) -> str:
        parts = [f"applied: {s}" for s in self.applied] + [f"not applied: {s}" for s in self.refused]
        return "; ".join(parts) or "no real-time measures requested"


def apply_realtime(options: RealtimeOptions | None) -> RealtimeReport:
    """Apply ``options`` to the calling thread/process. Never raises for a refusal; see the report."""
    report = RealtimeReport()
    if options is None:
        return report
    if options.fifo_priority is not None:
        _set_fifo(int(options.fifo_priority), report)
    if options.cpus is not None:
        _set_affinity(set(options.cpus), report)
    if options.lock_memory:
        _lock_memory(report)
    if options.freeze_gc:
        gc.collect()
        gc.freeze()
        report.applied.append(f"garbage collector frozen ({gc.get_freeze_count()} objects moved to the permanent generation)")
        report._undo.append(gc.unfreeze)
    return report


def _refuse(report: RealtimeReport, message: str) -> None:
    report.refused.append(message)
    _say_once("real-time setup: " + message)


def _set_fifo(priority: int, report: RealtimeReport) -> None:
    if not hasattr(os, "sched_setscheduler"):
        _refuse(report, f"SCHED_FIFO priority {priority}: this platform ({sys.platform}) has no sched_setscheduler")
        return
    lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
    if not lo <= priority <= hi:
        _refuse(report, f"SCHED_FIFO priority {priority} is outside {lo}..{hi}")
        return
    try:
        old_policy = os.sched_getscheduler(0)
        old_param = os.sched_getparam(0)
        # pid 0 is the calling thread on Linux: only the control thread becomes real-time.
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        _refuse(report, f"SCHED_FIFO priority {priority}: permission denied (run as root, grant CAP_SYS_NICE, or raise the rtprio limit); running at normal priority")
        return
    except OSError as exc:
        _refuse(report, f"SCHED_FIFO priority {priority}: {exc}")
        return
    report.applied.append(f"SCHED_FIFO priority {priority}")
    report._undo.append(lambda: os.sched_setscheduler(0, old_policy, old_param))


def _set_affinity(cpus: set[int], report: RealtimeReport) -> None:
    if not hasattr(os, "sched_setaffinity"):
        _refuse(report, f"CPU affinity {sorted(cpus)}: not supported on {sys.platform}")
        return
    try:
        old = os.sched_getaffinity(0)
        os.sched_setaffinity(0, cpus)
    except (OSError, ValueError) as exc:
        _refuse(report, f"CPU affinity {sorted(cpus)}: {exc} (available: {sorted(os.sched_getaffinity(0))})")
        return
    report.applied.append(f"pinned to CPUs {sorted(cpus)}")
    report._undo.append(lambda: os.sched_setaffinity(0, old))


def _lock_memory(report: RealtimeReport) -> None:
    if not sys.platform.startswith("linux"):
        _refuse(report, f"memory locking: mlockall is only used on Linux, not {sys.platform}")
        return
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    except OSError as exc:
        _refuse(report, f"memory locking: cannot load libc ({exc})")
        return
    MCL_CURRENT, MCL_FUTURE = 1, 2
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
        errno = ctypes.get_errno()
        _refuse(report, f"memory locking: mlockall failed ({os.strerror(errno)}; raise 'ulimit -l' or grant CAP_IPC_LOCK)")
        return
    report.applied.append("memory locked (mlockall current and future)")
