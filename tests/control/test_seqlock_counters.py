"""The seqlock's counters add up over reads (found by mutation testing: each state was read once, so a
counter set to 1 instead of incremented passed)."""

from __future__ import annotations

import pytest

from edge.control.handoff import SlotReader, SlotWriter
from edge.control.handoff.segment import SEQ
from edge.control.handoff.slot import read_cell


def _dead_writer(w) -> None:
    w._seg.buf[w._off] |= 1  # the writer died between its first and last store: odd sequence


def _flipped_payload_byte(w) -> None:
    w._seg.buf[w._off + 32] ^= 0xFF  # a payload byte the CRC no longer matches


@pytest.mark.parametrize("damage, max_retries, expected", [
    (_dead_writer, 3, {"reads": 0, "retries": 8, "crc_rejects": 0, "fallbacks": 2}),
    (_flipped_payload_byte, 2, {"reads": 0, "retries": 0, "crc_rejects": 6, "fallbacks": 2}),
], ids=["dead_writer_retries", "crc_rejects"])
def test_read_cell_counts_every_attempt_reject_and_fallback_of_a_bad_cell(damage, max_retries, expected):
    with SlotWriter(("a", "b"), checksum=True) as w:
        w.write_values((1.0, 2.0))
        damage(w)
        with SlotReader(w.name, max_retries=max_retries) as r:
            for _ in range(2):
                assert read_cell(r._buf, r._off, r._body_slice, r.max_retries, r.stats, r.checksum,
                                 SEQ.unpack_from(r._buf, r._off)[0]) is None
            assert r.stats.as_dict() == expected


def test_slot_read_new_returns_only_what_is_newer_than_asked():
    with SlotWriter(("a", "b")) as w, SlotReader(w.name) as r:
        assert r.read_new(0) is None  # nothing written yet
        w.write_values((1.0, 2.0))
        first = r.read_new(0)
        assert first is not None and first.seq == 1 and first.values == (1.0, 2.0)
        assert r.read_new(1) is None and r.read_new(5) is None
        w.write_values((3.0, 4.0))
        w.write_values((5.0, 6.0))
        newest = r.read_new(1)
        assert newest.seq == 3 and newest.values == (5.0, 6.0)  # the newest, not the next
        w._seg.buf[w._off] |= 1  # a write of seq 4 in progress: not published yet
        assert r.read_new(3) is None


def test_slot_read_new_on_a_closed_reader_is_an_operation_error():
    import pytest

    from edge.errors import OperationError

    with SlotWriter(("a",)) as w:
        r = SlotReader(w.name)
        r.close()
        with pytest.raises(OperationError):
            r.read_new(0)


def test_slot_read_new_gives_nothing_when_the_newer_value_was_torn_by_a_dying_writer():
    with SlotWriter(("a",)) as w, SlotReader(w.name, max_retries=2) as r:
        w.write_values((1.0,))
        assert r.read_new(0).seq == 1
        w.write_values((2.0,))  # published, but not read before ...
        w.write_values((3.0,))
        w._seg.buf[w._off] = (w._seg.buf[w._off] & ~1) - 1  # ... the writer died writing seq 3: odd word 5
        # The sequence word says 2 is out, but only seq 1 can be read back: nothing newer than 1.
        assert r.read_new(1) is None
        assert r.stats.fallbacks == 1
