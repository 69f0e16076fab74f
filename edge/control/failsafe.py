"""Failsafe for a shared estimate: stale or non-finite means lost, and lost means the safe action now.

The control step calls :meth:`Failsafe.check` with what it just read from a
:class:`~edge.control.handoff.SlotReader` once per cycle. An estimate older than ``max_age_s``, with a
non-finite value, or never written, is *lost*: the safe action (coast or brake) runs in that same
cycle, so within one control period of the age crossing the threshold. When fresh, finite data returns
for ``recover_after`` consecutive cycles, ``on_recover`` runs (reset the PIDs) and ``check`` returns
True again. Every loss is counted, by reason.

Example::

    guard = Failsafe(max_age_s=0.03, safe_action=motor.brake, on_recover=cascade.reset)
    sample = reader.read()
    if guard.check(sample):
        motor.value = cascade.update(0.0, speed, sample["angle_rad"], tick.dt_s)
"""

from __future__ import annotations

import logging
import math
from typing import Callable, Iterable

from edge.errors import EdgeValueError

__all__ = ["Failsafe"]

log = logging.getLogger("edge.control")


class Failsafe:
    """Staleness / validity guard with a safe action and event counters.

    ``state`` is ``"waiting"`` (no data yet), ``"ok"`` or ``"lost"``. ``repeat_safe_action`` re-runs
    the safe action every lost cycle (re-asserting the brake is harmless and survives a driver that
    was re-energised elsewhere); otherwise once per event. Counters: ``lost_events`` (ok → lost
    transitions), ``stale_events``, ``nonfinite_events``, ``recoveries``, ``lost_cycles`` (cycles
    spent not ok, waiting included), ``safe_actions`` (calls made).
    """

    def __init__(
        self,
        max_age_s: float,
        safe_action: Callable[[], object],
        *,
        on_recover: Callable[[], object] | None = None,
        recover_after: int = 1,
        repeat_safe_action: bool = True,
        name: str = "estimate",
    ):
        if not (max_age_s > 0 and math.isfinite(max_age_s)):
            raise EdgeValueError(f"max_age_s must be a finite age > 0 s, got {max_age_s!r}")
        if not callable(safe_action):
            raise EdgeValueError(f"safe_action must be callable (e.g. motor.brake), got {safe_action!r}")
        if recover_after < 1:
            raise EdgeValueError(f"recover_after must be >= 1 cycle, got {recover_after}")
        self.max_age_s = float(max_age_s)
        self.safe_action = safe_action
        self.on_recover = on_recover
        self.recover_after = int(recover_after)
        self.repeat_safe_action = repeat_safe_action
        self.name = name
        self.state = "waiting"
        self.reason = "no data yet"
        self.lost_events = 0
        self.stale_events = 0
        self.nonfinite_events = 0
        self.recoveries = 0
        self.lost_cycles = 0
        self.safe_actions = 0
        self._good_run = 0

    @property
    def ok(self) -> bool:
        return self.state == "ok"

    def check(self, sample) -> bool:
        """Check a :class:`~edge.control.handoff.Sample` (anything with ``age_s``, ``values``, ``seq``)."""
        if getattr(sample, "seq", 1) == 0:
            return self.check_values(math.inf, ())
        return self.check_values(sample.age_s, sample.values)

    def check_values(self, age_s: float, values: Iterable[float] = (), *, max_age_s: float | None = None) -> bool:
        """Check an estimate of age ``age_s`` (seconds) and its ``values``; True when it may be used.
        ``max_age_s`` sets the limit from this check on (an estimator whose mode changes it, e.g.
        fusion degraded to the camera alone); None keeps the current one."""
        if max_age_s is not None and max_age_s != self.max_age_s:
            if not (max_age_s > 0 and math.isfinite(max_age_s)):
                raise EdgeValueError(f"max_age_s must be a finite age > 0 s, got {max_age_s!r}; pass None to keep "
                                     f"the current {self.max_age_s} s")
            self.max_age_s = float(max_age_s)
        if not (age_s <= self.max_age_s):  # NaN ages count as stale too
            bad = "stale"
        elif not all(map(math.isfinite, values)):
            bad = "non-finite"
        else:
            bad = None

        if bad is None:
            if self.state == "ok":
                return True
            self._good_run += 1
            if self._good_run < self.recover_after:
                self._lost_cycle()
                return False
            was_lost = self.state == "lost"
            self.state, self.reason = "ok", ""
            self._good_run = 0
            if was_lost:
                self.recoveries += 1
                log.info("%s: fresh data again, control resumes (recovery %d)", self.name, self.recoveries)
            if self.on_recover is not None:
                self.on_recover()
            return True

        self._good_run = 0
        if self.state == "ok":
            self.lost_events += 1
            if bad == "stale":
                self.stale_events += 1
            else:
                self.nonfinite_events += 1
            self.state = "lost"
            self.reason = f"{bad} (age {age_s:.4f} s, limit {self.max_age_s} s)" if bad == "stale" else bad
            log.warning("%s lost: %s; running the safe action", self.name, self.reason)
            self.safe_actions += 1
            self.safe_action()
            self.lost_cycles += 1
            return False
        self._lost_cycle()
        return False

    def _lost_cycle(self) -> None:
        self.lost_cycles += 1
        if self.repeat_safe_action or self.safe_actions == 0:
            self.safe_actions += 1
            self.safe_action()

    def counters(self) -> dict[str, int]:
        return {
            "lost_events": self.lost_events,
            "stale_events": self.stale_events,
            "nonfinite_events": self.nonfinite_events,
            "recoveries": self.recoveries,
            "lost_cycles": self.lost_cycles,
            "safe_actions": self.safe_actions,
        }

    def __repr__(self) -> str:
        return f"Failsafe({self.name!r}, state={self.state!r}, max_age_s={self.max_age_s}, {self.counters()})"
