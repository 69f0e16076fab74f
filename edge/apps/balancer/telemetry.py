"""The control role's records: one row per control cycle and one per new camera estimate, by field name."""

from __future__ import annotations

from typing import Mapping

import numpy as np

from edge.errors import EdgeValueError

__all__ = ["STATE_CODES", "Telemetry"]

#: Control-state codes in the telemetry.
STATE_CODES = {"waiting": 0, "ok": 1, "lost": 2, "fallen": 3}


class Telemetry:
    """Preallocated per-cycle and per-frame records (no allocation in the loop; the oldest are kept,
    later ones counted in ``dropped_*`` once full).

    Cycle fields: :attr:`CYCLE_FIELDS`; frame fields (one row per new camera estimate the control
    role saw): :attr:`FRAME_FIELDS`. Times on the control clock; ``*_cpu_s`` are CPU durations.
    :meth:`add_cycle` and :meth:`add_frame` take every field by name.

    Example::

        tel = Telemetry(cycles=1000)
        tel.add_cycle(t_s=0.01, angle_rad=0.02, ...)     # all of CYCLE_FIELDS
        tel.cycles("angle_rad")                          # the recorded column
    """

    CYCLE_FIELDS = ("t_s", "angle_rad", "rate_rads", "speed_mps", "lean_setpoint_rad", "volts", "command",
                    "state", "age_s", "read_cpu_s", "control_cpu_s", "pwm_cpu_s")
    FRAME_FIELDS = ("seq", "capture_t_s", "angle_rad", "capture_wait_s", "preprocess_s", "inference_s",
                    "handoff_s", "read_cpu_s", "control_cpu_s", "pwm_cpu_s", "frame_to_slot_s", "frame_to_pwm_s")

    def __init__(self, cycles: int = 100_000, frames: int | None = None):
        self.cycle = np.full((int(cycles), len(self.CYCLE_FIELDS)), np.nan)
        self.frame = np.full((int(frames if frames is not None else cycles), len(self.FRAME_FIELDS)), np.nan)
        self.n_cycles = 0
        self.n_frames = 0
        self.dropped_cycles = 0
        self.dropped_frames = 0
        self._ci = {f: i for i, f in enumerate(self.CYCLE_FIELDS)}
        self._fi = {f: i for i, f in enumerate(self.FRAME_FIELDS)}

    def add_cycle(self, **fields: float) -> None:
        """Record one control cycle: every one of :attr:`CYCLE_FIELDS` by name."""
        if self.n_cycles < len(self.cycle):
            self.cycle[self.n_cycles] = _row(self.CYCLE_FIELDS, fields)
            self.n_cycles += 1
        else:
            self.dropped_cycles += 1

    def add_frame(self, **fields: float) -> None:
        """Record one new camera estimate: every one of :attr:`FRAME_FIELDS` by name."""
        if self.n_frames < len(self.frame):
            self.frame[self.n_frames] = _row(self.FRAME_FIELDS, fields)
            self.n_frames += 1
        else:
            self.dropped_frames += 1

    def cycles(self, name: str) -> np.ndarray:
        return self.cycle[: self.n_cycles, self._ci[name]]

    def frames(self, name: str) -> np.ndarray:
        return self.frame[: self.n_frames, self._fi[name]]


def _row(names: tuple[str, ...], fields: Mapping[str, float]) -> tuple[float, ...]:
    """``fields`` in the order of ``names``; every name present and no other (a typo must not leave NaN)."""
    try:
        row = tuple(fields[name] for name in names)
    except KeyError as exc:
        raise EdgeValueError(f"telemetry row misses field {exc}; it needs {list(names)}") from None
    if len(fields) != len(names):
        raise EdgeValueError(f"telemetry row has unknown fields {sorted(set(fields) - set(names))}")
    return row
