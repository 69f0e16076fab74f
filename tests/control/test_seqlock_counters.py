"""The seqlock's counters add up over reads (found by mutation testing: each state was read once, so a
counter set to 1 instead of incremented passed)."""

from __future__ import annotations

from edge.control.handoff import SlotReader, SlotWriter
from edge.control.handoff.segment import SEQ
from edge.control.handoff.slot import read_cell


def test_read_cell_counts_every_attempt_and_fallback_of_a_dead_writers_cell():
    with SlotWriter(("a", "b"), checksum=True) as w:
        w.write_values((1.0, 2.0))
        w._seg.buf[w._off] |= 1  # the writer died between its first and last store: odd sequence
        with SlotReader(w.name, max_retries=3) as r:
            for _ in range(2):
                assert read_cell(r._buf, r._off, r._body_slice, r.max_retries, r.stats, r.checksum,
                                 SEQ.unpack_from(r._buf, r._off)[0]) is None
            assert r.stats.as_dict() == {"reads": 0, "retries": 8, "crc_rejects": 0, "fallbacks": 2}


def test_read_cell_counts_every_crc_reject():
    with SlotWriter(("a", "b"), checksum=True) as w:
        w.write_values((1.0, 2.0))
        w._seg.buf[w._off + 32] ^= 0xFF  # a payload byte the CRC no longer matches
        with SlotReader(w.name, max_retries=2) as r:
            for _ in range(2):
                assert read_cell(r._buf, r._off, r._body_slice, r.max_retries, r.stats, r.checksum,
                                 SEQ.unpack_from(r._buf, r._off)[0]) is None
            assert r.stats.as_dict() == {"reads": 0, "retries": 0, "crc_rejects": 6, "fallbacks": 2}
