"""Latest-value handoff between processes: a single-writer, many-reader seqlock in shared memory.

The inference process writes its newest estimate into a :class:`SlotWriter`; the control process reads
it at its own fixed rate through a :class:`SlotReader`. Readers never block, never return a torn value,
and always learn how old the value is, so a dead or slow writer shows up as a growing ``age_s`` that a
:class:`edge.control.failsafe.Failsafe` turns into a safe action. :class:`FrameRingWriter` /
:class:`FrameRingReader` are the same protocol over a ring of fixed-shape frames (camera → inference).

Example::

    writer = SlotWriter(("roll_rad", "sideslip_rad"))            # inference process
    writer.write(roll_rad=0.01, sideslip_rad=-0.002)
    sample = SlotReader(writer.name).read()                      # control process: sample["roll_rad"], sample.age_s

The parts: :mod:`~edge.control.handoff.slot` (the seqlock protocol, its memory-ordering argument, and
the slot), :mod:`~edge.control.handoff.frame_ring` (the ring) and :mod:`~edge.control.handoff.segment`
(the shared-memory segment's layout and lifecycle: create, attach, unlink, stale-segment sweep).
"""

from edge.control.handoff.frame_ring import Frame, FrameRingReader, FrameRingWriter
from edge.control.handoff.segment import NAME_PREFIX, sweep_stale_segments
from edge.control.handoff.slot import ReaderStats, Sample, SlotReader, SlotWriter

__all__ = [
    "Sample",
    "ReaderStats",
    "SlotWriter",
    "SlotReader",
    "FrameRingWriter",
    "FrameRingReader",
    "Frame",
    "sweep_stale_segments",
    "NAME_PREFIX",
]
