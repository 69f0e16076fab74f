"""The shared-memory latest-value slot: protocol, lifecycle, crash safety and a cross-process torn-read stress."""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import signal
import subprocess
import sys
import time
from multiprocessing import shared_memory
from pathlib import Path

import numpy as np
import pytest

from edge.control.failsafe import Failsafe
from edge.control.handoff import (
    FrameRingReader,
    FrameRingWriter,
    SlotReader,
    SlotWriter,
    sweep_stale_segments,
)
from edge.control.handoff.segment import SEQ
from edge.control.handoff.slot import read_cell
from edge.errors import EdgeValueError, InitialisationError, OperationError
from tests.control import _handoff_procs as procs

ROOT = Path(__file__).resolve().parents[2]
PROCS = Path(procs.__file__).resolve()


class FakeClock:
    def __init__(self, t: float = 100.0):
        self.t = t

    def now(self) -> float:
        return self.t

    def sleep_until(self, deadline_s: float) -> None:
        self.t = max(self.t, deadline_s)

    def sleep(self, duration_s: float) -> None:
        self.t += duration_s


def _shm_exists(name: str) -> bool:
    return os.path.exists(f"/dev/shm/{name}")


def _wait_for(predicate, timeout_s: float = 10.0, poll_s: float = 0.01) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(poll_s)
    return predicate()


def _spawn(*args: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), str(PROCS.parent)]))
    # stderr dropped: the killed helpers' resource trackers announce the cleanup we are testing for
    p = subprocess.Popen([sys.executable, str(PROCS), *args], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env, cwd=ROOT)
    line = p.stdout.readline().strip()
    assert line == "ready", f"helper process did not start: {line!r}"
    return p


def _unique(label: str) -> str:
    return f"edge_test_{label}_{os.getpid()}_{time.monotonic_ns() % 10**9}"


# -- the protocol in one process ------------------------------------------------------------------


def test_roundtrip_named_fields_and_age():
    clock = FakeClock()
    with SlotWriter(("roll_rad", "sideslip_rad"), clock=clock) as w, SlotReader(w.name, clock=clock) as r:
        s = r.read()
        assert s.seq == 0 and not s.valid and s.age_s == math.inf and all(math.isnan(v) for v in s.values)
        assert w.write(roll_rad=0.25, sideslip_rad=-0.125) == 1
        clock.t += 0.004
        s = r.read()
        assert (s.seq, s.values, s["sideslip_rad"]) == (1, (0.25, -0.125), -0.125)
        assert s.age_s == pytest.approx(0.004) and s.valid and s.finite
        assert s.as_dict() == {"roll_rad": 0.25, "sideslip_rad": -0.125}
        w.write((1.0, 2.0), stamp_s=50.0)  # a capture time given by the writer
        assert r.read().age_s == pytest.approx(clock.t - 50.0)
        assert r.stats.reads == 3 and r.stats.retries == 0 and r.stats.crc_rejects == 0
        with pytest.raises(KeyError, match="roll_rad"):
            s["yaw"]


def test_write_validation_loses_nothing():
    with SlotWriter(("a", "b")) as w, SlotReader(w.name, fields=("a", "b")) as r:
        w.write(a=1.0, b=2.0)
        for bad in ({"a": 1.0}, {"a": 1.0, "b": 2.0, "c": 3.0}, (1.0,), (1.0, 2.0, 3.0)):
            with pytest.raises(EdgeValueError):
                w.write(bad)
        assert r.read().values == (1.0, 2.0) and w.seq == 1
    with pytest.raises(EdgeValueError):
        SlotWriter(())
    with pytest.raises(EdgeValueError):
        SlotWriter(("a", "a"))
    with pytest.raises(EdgeValueError):
        SlotWriter(("not an identifier",))
    with pytest.raises(EdgeValueError):
        SlotWriter(("a",), name="bad/name")


def test_reader_checks_fields_and_missing_name():
    with SlotWriter(("angle_rad",)) as w:
        with pytest.raises(InitialisationError, match="fields"):
            SlotReader(w.name, fields=("roll_rad",))
    with pytest.raises(InitialisationError, match="start the writer"):
        SlotReader(_unique("missing"))


def test_close_twice_and_use_after_close():
    w = SlotWriter(("x",))
    r = SlotReader(w.name)
    r.close()
    r.close()
    with pytest.raises(OperationError):
        r.read()
    name = w.name
    w.close()
    w.close()
    assert not _shm_exists(name)
    with pytest.raises(OperationError):
        w.write_values((1.0,))


def test_writer_dead_mid_write_gives_previous_value_with_growing_age():
    clock = FakeClock()
    w = SlotWriter(("angle_rad",), clock=clock)
    r = SlotReader(w.name, clock=clock, max_retries=4)
    try:
        w.write_values((0.5,))
        assert r.read().values == (0.5,)
        # A writer killed between its two sequence stores leaves seq odd forever.
        off = w._off
        seq = int.from_bytes(w._seg.buf[off:off + 8], "little")
        w._seg.buf[off:off + 8] = (seq + 1).to_bytes(8, "little")
        w._seg.buf[off + 24:off + 32] = np.float64(99.0).tobytes()  # half-written payload
        clock.t += 0.5
        s = r.read()
        assert s.values == (0.5,) and s.seq == 1 and s.age_s == pytest.approx(0.5)
        assert r.stats.fallbacks == 1 and r.stats.retries == 5
        fresh = SlotReader(w.name, clock=clock, max_retries=2)  # a reader that never saw a value
        assert fresh.read().age_s == math.inf
        fresh.close()
    finally:
        r.close()
        w.close()


def test_crc_rejects_a_corrupt_payload_even_with_matching_sequence():
    with SlotWriter(("a", "b"), checksum=True) as w, SlotReader(w.name, max_retries=3) as r:
        assert r.checksum  # the reader follows the writer's header flag
        w.write_values((1.0, 2.0))
        assert r.read().values == (1.0, 2.0)
        w.write_values((3.0, 4.0))
        # Flip one payload byte behind the protocol's back: what a reordered (ARM) store could expose.
        w._seg.buf[w._off + 32] ^= 0xFF
        s = r.read()
        assert s.values == (1.0, 2.0) and r.stats.crc_rejects == 4 and r.stats.fallbacks == 1


def test_fixed_name_collision_with_live_writer_is_refused():
    name = _unique("live")
    with SlotWriter(("x",), name=name):
        with pytest.raises(InitialisationError, match="alive"):
            SlotWriter(("x",), name=name)


def test_fixed_name_of_a_foreign_segment_is_refused():
    name = _unique("foreign")
    shm = shared_memory.SharedMemory(name=name, create=True, size=128)
    try:
        with pytest.raises(InitialisationError, match="not an edge handoff segment"):
            SlotWriter(("x",), name=name)
    finally:
        shm.close()
        shm.unlink()


def test_random_names_do_not_collide():
    writers = [SlotWriter(("x",), label="many") for _ in range(20)]
    try:
        assert len({w.name for w in writers}) == 20
    finally:
        for w in writers:
            w.close()


# -- lifecycle across processes ---------------------------------------------------------------------


def test_killed_writer_segment_is_removed_by_its_tracker():
    name = _unique("crash")
    p = _spawn("create-and-hang", name, "tracked")
    assert _shm_exists(name)
    p.send_signal(signal.SIGKILL)
    p.wait()
    # The writer's resource tracker sees its last client gone and unlinks what was left.
    assert _wait_for(lambda: not _shm_exists(name), timeout_s=15)


def test_sweep_removes_a_dead_writers_untracked_segment_and_name_is_reclaimed():
    name = _unique("untracked")
    p = _spawn("create-and-hang", name, "untracked")
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert _shm_exists(name)  # nobody else would clean this one up
    with SlotWriter(("x",), name=name) as w:  # a dead writer's fixed name is reclaimed
        assert w.seq == 0
    p = _spawn("create-and-hang", name, "untracked")
    p.send_signal(signal.SIGKILL)
    p.wait()
    removed = sweep_stale_segments(prefix="edge_test_untracked")
    assert name in removed and not _shm_exists(name)


def test_a_reader_exiting_never_unlinks_the_writers_segment():
    with SlotWriter(("x",)) as w:
        w.write_values((7.0,))
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), str(PROCS.parent)]))
        for how in ("clean", "hard"):
            out = subprocess.run([sys.executable, str(PROCS), "attach-and-exit", w.name, how], env=env,
                                 capture_output=True, text=True, timeout=60)
            assert out.stdout.strip() == "7.0", out.stderr
        time.sleep(0.2)
        assert _shm_exists(w.name)
        assert SlotReader(w.name).read().values == (7.0,)


def test_killed_writer_trips_the_failsafe_and_a_restarted_writer_recovers_it():
    name = _unique("failsafe")
    writer = _spawn("paced", name, "0.001")
    braked = []
    guard = Failsafe(max_age_s=0.05, safe_action=lambda: braked.append(time.monotonic()))
    reader = SlotReader(name, fields=("angle_rad",))
    try:
        assert _wait_for(lambda: guard.check(reader.read()), timeout_s=10)
        assert guard.state == "ok" and guard.lost_events == 0
        braked_before = len(braked)  # the safe action also ran while waiting for the first value
        writer.send_signal(signal.SIGKILL)
        writer.wait()
        age_then = reader.read().age_s
        assert _wait_for(lambda: not guard.check(reader.read()), timeout_s=10)
        assert guard.lost_events == 1 and guard.stale_events == 1 and len(braked) == braked_before + 1
        assert reader.read().age_s > age_then  # a dead writer shows as growing age
        assert not reader.writer_alive()
        # A new writer takes the name over; the reader switches to it and control resumes.
        writer = _spawn("paced", name, "0.001")
        assert _wait_for(lambda: reader.reconnect() or reader.writer_alive(), timeout_s=10)
        assert _wait_for(lambda: guard.check(reader.read()), timeout_s=10)
        assert guard.recoveries == 1 and guard.lost_events == 1
    finally:
        reader.close()
        writer.send_signal(signal.SIGKILL)
        writer.wait()


def _run_stress(writer_body, reader_body, n_updates: int, n_readers: int, checksum) -> tuple[int, list[dict]]:
    """Writer and readers in separate (spawned) processes, starting together at a barrier (so a loaded
    machine cannot let the writer finish before a reader has begun); returns (values written, reports)."""
    ctx = mp.get_context("spawn")
    names, results = ctx.Queue(), ctx.Queue()
    start, release = ctx.Barrier(n_readers + 1), ctx.Event()
    writer = ctx.Process(target=writer_body, args=(names, n_updates, start, release, checksum))
    writer.start()
    readers = []
    try:
        name = names.get(timeout=60)
        readers = [ctx.Process(target=reader_body, args=(name, n_updates, results, start)) for _ in range(n_readers)]
        for p in readers:
            p.start()
        _, written, write_s = names.get(timeout=300)
        reports = [results.get(timeout=300) for _ in readers]
    finally:
        release.set()
        for p in readers + [writer]:
            p.join(30)
            if p.is_alive():
                p.kill()
    print(f"\n{written} updates in {write_s:.2f} s; readers: {reports}")
    return written, reports


@pytest.mark.slow
@pytest.mark.parametrize("checksum", [False, True], ids=["sequence-only", "with-crc"])
def test_torn_read_stress_one_million_updates_across_processes(checksum):
    """Writer and two readers in separate processes; every payload carries its own checksum field.
    Both protocols: the sequence check alone (the default on x86) and with the CRC (ARM's default)."""
    n_updates = 1_000_000
    written, reports = _run_stress(procs.stress_writer, procs.stress_reader, n_updates, 2, checksum)
    assert written == n_updates
    for rep in reports:
        assert rep["torn"] == 0, rep
        assert rep["non_monotonic"] == 0, rep
        assert rep["raw_regressions"] == 0, rep  # every sequence store is a single 8-byte store
        assert rep["last_seq"] == n_updates, rep  # every reader saw the final value
        # ...and really ran concurrently with the writer (a loaded 2-core machine saw 384 distinct values)
        assert rep["distinct"] > 100, rep
        assert rep["stats_crc_rejects"] == 0, rep  # x86: the sequence check alone already excludes tearing


@pytest.mark.parametrize("n_frames", [pytest.param(30_000, id="short"),
                                      pytest.param(300_000, id="long", marks=pytest.mark.slow)])
@pytest.mark.parametrize("checksum", [False, True], ids=["sequence-only", "with-crc"])
def test_frame_ring_torn_read_stress_across_processes(checksum, n_frames):
    """The slot's stress on the ring: a writer cycling 16 KiB frames through 2 cells as fast as it can,
    two readers checking every frame they get against the pattern (and stamp) of its own number. Without
    the before/after sequence compare of read_cell the short run already returns torn frames."""
    written, reports = _run_stress(procs.ring_stress_writer, procs.ring_stress_reader, n_frames, 2, checksum)
    assert written == n_frames
    for rep in reports:
        assert rep["torn"] == 0 and rep["non_monotonic"] == 0, rep
        assert rep["last_seq"] == n_frames, rep
        assert rep["distinct"] > 10, rep  # the readers really ran alongside the writer
        if n_frames >= 100_000:  # ...and, in the long run, writes really overlapped their copies
            assert rep["distinct"] > 100 and rep["stats_retries"] > 0, rep
        assert rep["stats_crc_rejects"] == 0, rep  # x86: the sequence check alone already excludes tearing


def test_frame_ring_with_a_writer_dead_mid_write_gives_the_previous_frame():
    """A writer killed between its two sequence stores leaves the cell it was writing odd forever: the
    reader keeps returning the last complete frame, its age growing, and never the half-written one."""
    clock = FakeClock()
    with FrameRingWriter((4, 4), np.uint8, cells=3, clock=clock) as w, FrameRingReader(w.name, clock=clock) as r:
        for i in range(1, 4):
            w.write(np.full((4, 4), i, np.uint8))
        buf, off = w._seg.buf, w._cells_at  # frame 4 goes to cell 0, over frame 1
        buf[off:off + 8] = SEQ.pack(2 * 4 - 1)  # odd: frame 4 in progress...
        buf[off + 24:off + 24 + 16] = bytes([44] * 16)  # ...its payload half written, then the writer died
        clock.t += 0.25
        got = r.latest()
        assert got.seq == 3 and (got.data == 3).all() and got.age_s == pytest.approx(0.25)
        assert r.stats.fallbacks == 0 and r.read_new(3) is None
        clock.t += 0.25
        assert r.latest().age_s == pytest.approx(0.5)  # the dead writer shows as a growing age
        # The odd cell handed to the seqlock read itself (as a write starting between scan and copy would):
        got = read_cell(buf, off, slice(off + 8, off + 24 + 16), 3, r.stats, r.checksum, SEQ.unpack_from(buf, off)[0])
        assert got is None and r.stats.retries == 4 and r.stats.fallbacks == 1


def test_frame_ring_crc_rejects_a_corrupt_frame_even_with_matching_sequence():
    with FrameRingWriter((4, 4), np.uint8, cells=3, checksum=True) as w, FrameRingReader(w.name, max_retries=3) as r:
        assert r.checksum  # the reader follows the writer's header flag
        w.write(np.full((4, 4), 1, np.uint8))
        assert (r.latest().data == 1).all()
        w.write(np.full((4, 4), 2, np.uint8))
        # Flip one payload byte behind the protocol's back: what a reordered (ARM) store could expose.
        w._seg.buf[w._cells_at + w._stride + 24 + 5] ^= 0xFF
        got = r.latest()
        assert got.seq == 1 and (got.data == 1).all()
        assert r.stats.crc_rejects == 4 and r.stats.fallbacks == 1
        # ...and the stamp is inside the CRC too
        w.write(np.full((4, 4), 3, np.uint8), stamp_s=5.0)
        w._seg.buf[w._cells_at + 2 * w._stride + 16] ^= 0x01
        assert r.latest().seq == 1 and r.stats.crc_rejects == 8


class _WriteDuringCopy(bytearray):
    """A segment's bytes (``before``) on which a whole write (giving ``after``) lands while the reader
    copies a cell: that copy gets the old first half and the new second half, and the sequence word
    has moved on. Only the before/after sequence compare can tell; deterministic, unlike a stress."""

    def __init__(self, before: bytes, after: bytes):
        super().__init__(before)
        self.after, self.fired = after, False

    def __getitem__(self, key):
        if isinstance(key, slice) and not self.fired and len(range(*key.indices(len(self)))) > 8:
            self.fired = True
            old, new = bytes(bytearray.__getitem__(self, key)), self.after[key]
            self[:] = self.after
            return memoryview(old[:len(old) // 2] + new[len(old) // 2:])
        item = bytearray.__getitem__(self, key)
        return memoryview(item) if isinstance(key, slice) else item  # as a mapped segment's memoryview does


@pytest.mark.parametrize("path", ["read_cell", "SlotReader.read", "FrameRingReader.latest"])
def test_a_write_landing_during_the_copy_is_retried_not_returned(path):
    if path == "FrameRingReader.latest":
        with FrameRingWriter((8, 8), np.uint8, cells=2, checksum=False) as w, FrameRingReader(w.name) as r:
            for i in (1, 2):
                w.write(np.full((8, 8), i, np.uint8))
            before = bytes(w._seg.buf)
            for i in (3, 4):  # frame 4 lands in frame 2's cell, the one the reader copies
                w.write(np.full((8, 8), i, np.uint8))
            mapped, r._seg.buf = r._seg.buf, _WriteDuringCopy(before, bytes(w._seg.buf))
            try:
                got = r.latest()
            finally:
                r._seg.buf = mapped  # the segment unmaps its own buffer on close
            assert got.seq == 4 and (got.data == 4).all() and r.stats.retries == 1
        return
    with SlotWriter(("a", "b", "c", "d"), checksum=False) as w, SlotReader(w.name) as r:
        w.write_values((1.0, 1.0, 1.0, 1.0), stamp_s=1.0)
        before = bytes(w._seg.buf)
        w.write_values((2.0, 2.0, 2.0, 2.0), stamp_s=2.0)
        buf = _WriteDuringCopy(before, bytes(w._seg.buf))
        if path == "SlotReader.read":
            r._buf = buf
            s = r.read()
            got = (s.seq, s.stamp_s, s.values)
        else:
            raw, cell = read_cell(buf, r._off, r._body_slice, r.max_retries, r.stats, False,
                                  SEQ.unpack_from(buf, r._off)[0])
            unpacked = r._body.unpack_from(cell, 8)
            got = (raw >> 1, unpacked[0], unpacked[1:])
        assert got == (2, 2.0, (2.0,) * 4) and r.stats.retries == 1


def test_checksum_default_follows_the_cpus_memory_order(monkeypatch):
    import platform

    for machine, expected in (("x86_64", False), ("AMD64", False), ("aarch64", True), ("armv7l", True), ("riscv64", True)):
        monkeypatch.setattr(platform, "machine", lambda m=machine: m)
        with SlotWriter(("a",)) as w, SlotReader(w.name) as r, FrameRingWriter((2, 2)) as ring, FrameRingReader(ring.name) as rr:
            assert (w.checksum, r.checksum, ring.checksum, rr.checksum) == (expected,) * 4, machine
            w.write_values((1.5,))
            ring.write(np.full((2, 2), 7, np.uint8))
            assert r.read()["a"] == 1.5 and rr.latest().data.sum() == 28


def test_without_checksum_the_sequence_check_still_rejects_a_write_in_progress():
    with SlotWriter(("a",), checksum=False) as w, SlotReader(w.name, max_retries=2) as r:
        w.write_values((1.0,))
        assert r.read()["a"] == 1.0
        buf = w._seg.buf
        buf[w._off] |= 1  # the writer stopped between its first and last store
        buf[w._off + 24:w._off + 32] = bytes(8)
        assert r.read()["a"] == 1.0 and r.stats.retries == 3 and r.stats.fallbacks == 1


# Per state: the stats of one read with max_retries=3 and CRCs on (4 attempts before the fallback).
CELL_STATES = {
    "valid": {"reads": 1, "retries": 0, "crc_rejects": 0, "fallbacks": 0},
    "odd sequence": {"reads": 0, "retries": 4, "crc_rejects": 0, "fallbacks": 1},
    "bad crc": {"reads": 0, "retries": 0, "crc_rejects": 4, "fallbacks": 1},
    "never written": {"reads": 1, "retries": 0, "crc_rejects": 0, "fallbacks": 0},
}


@pytest.mark.parametrize("checksum", [True, False])
@pytest.mark.parametrize("state", list(CELL_STATES))
def test_slot_reads_inlined_seqlock_behaves_as_read_cell(state, checksum):
    """SlotReader.read carries its own copy of read_cell (inlined for speed): the same segment must
    give both the same accepted value (or none) and the same stats."""
    with SlotWriter(("a", "b"), checksum=checksum) as w:
        buf, off = w._seg.buf, w._off
        if state != "never written":
            w.write_values((1.0, 2.0))
        if state == "odd sequence":
            buf[off] |= 1  # the writer stopped between its first and last store
        if state == "bad crc":
            buf[off + 32] ^= 0xFF
        with SlotReader(w.name, max_retries=3) as inlined, SlotReader(w.name, max_retries=3) as shared:
            # As if it had accepted a value of another segment: read() then takes its full seqlock path
            # even for a never-written cell, instead of the unchanged-sequence shortcut.
            inlined._last_raw = 2 ** 64 - 2
            s = inlined.read()
            by_inlined = (s.seq, s.values) if s.seq else None
            got = read_cell(shared._buf, shared._off, shared._body_slice, shared.max_retries, shared.stats,
                            shared.checksum, SEQ.unpack_from(shared._buf, shared._off)[0])
            if got is not None:
                shared.stats.reads += 1  # read_cell's callers count the read they accept
            by_read_cell = None
            if got is not None and got[0] != 0:
                by_read_cell = (got[0] >> 1, shared._body.unpack_from(got[1], 8)[1:])
            assert by_inlined == by_read_cell
            assert inlined.stats.as_dict() == shared.stats.as_dict()
            if checksum:
                assert inlined.stats.as_dict() == CELL_STATES[state], state
                assert (by_inlined is not None) == (state == "valid")


# -- frame ring ----------------------------------------------------------------------------------


def test_frame_ring_roundtrip_and_latest_wins():
    rng = np.random.default_rng(0)
    clock = FakeClock()
    with FrameRingWriter((8, 6, 3), np.uint8, cells=3, clock=clock) as w, FrameRingReader(w.name, clock=clock) as r:
        assert not r.latest().valid and r.read_new(0) is None
        frames = [rng.integers(0, 255, (8, 6, 3), dtype=np.uint8) for _ in range(5)]
        for f in frames[:4]:
            w.write(f)
        got = r.latest()
        assert got.seq == 4 and np.array_equal(got.data, frames[3]) and got.data.shape == (8, 6, 3)
        assert r.read_new(4) is None
        clock.t += 0.02
        w.write(frames[4], stamp_s=clock.t - 0.005)
        got = r.read_new(4)
        assert got.seq == 5 and np.array_equal(got.data, frames[4]) and got.age_s == pytest.approx(0.005)
        with pytest.raises(EdgeValueError):
            w.write(np.zeros((8, 6), np.uint8))
        with pytest.raises(InitialisationError, match="frame ring"):
            SlotReader(w.name)


def test_close_without_unlink_hands_the_name_to_a_successor():
    name = _unique("handover")
    w = SlotWriter(("x",), name=name)
    w.write_values((3.0,))
    w.close(unlink=False)
    r = SlotReader(name)
    assert r.read().values == (3.0,) and not r.writer_alive()  # the last value stays readable
    with SlotWriter(("x",), name=name) as successor:  # no live writer: the name is taken over
        successor.write_values((4.0,))
        assert r.reconnect() and r.read().values == (4.0,)
    r.close()
    assert not _shm_exists(name)
