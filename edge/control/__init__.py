"""The real-time core: fixed-rate loop, PID and cascade PID, filters, shared-memory handoff, failsafe.

Everything here needs numpy and the standard library only, and takes its time from a clock object
(:class:`edge.clock.MonotonicClock` on a device, ``hil_sim.clock.SimClock`` in lockstep tests).

Example (the balancing robot's control process)::

    reader = SlotReader("edge_angle")                       # written by the inference process
    guard = Failsafe(max_age_s=0.03, safe_action=motor.brake, on_recover=cascade.reset)
    def step(tick):
        s = reader.read()
        if guard.check(s):
            motor.value = cascade.update(0.0, wheel_speed(), s["angle_rad"], tick.dt_s)
    FixedRateLoop(0.01, step, safe_action=motor.brake).run()
"""

from edge.control.failsafe import Failsafe
from edge.control.filters import AngleKalmanFilter, ComplementaryFilter, LowPassFilter, accel_tilt_rad, lowpass_alpha
from edge.control.handoff import (
    Frame,
    FrameRingReader,
    FrameRingWriter,
    ReaderStats,
    Sample,
    SlotReader,
    SlotWriter,
    sweep_stale_segments,
)
from edge.control.loop import FixedRateLoop, LoopStats, Tick
from edge.control.pid import PID, CascadePID, CascadeTerms, PIDTerms
from edge.control.realtime import RealtimeOptions, RealtimeReport, apply_realtime

__all__ = [
    "FixedRateLoop", "LoopStats", "Tick",
    "RealtimeOptions", "RealtimeReport", "apply_realtime",
    "PID", "PIDTerms", "CascadePID", "CascadeTerms",
    "LowPassFilter", "lowpass_alpha", "ComplementaryFilter", "accel_tilt_rad", "AngleKalmanFilter",
    "SlotWriter", "SlotReader", "Sample", "ReaderStats", "FrameRingWriter", "FrameRingReader", "Frame",
    "sweep_stale_segments",
    "Failsafe",
]
