"""The latest-value slot: a single-writer, many-reader seqlock over one shared-memory cell.

The inference process writes its newest estimate into a :class:`SlotWriter`; the control process reads
it at its own fixed rate through a :class:`SlotReader`. Readers never block, never return a torn value,
and always learn how old the value is. :func:`read_cell` is the protocol's read, shared with the frame
ring (:mod:`edge.control.handoff.frame_ring`); the segment itself is :mod:`edge.control.handoff.segment`.

Protocol and the guarantees it relies on
----------------------------------------
Each cell is ``[seq u64][crc u32][pad u32][stamp f64][payload]`` at a 64-byte-aligned offset.
The writer stores ``seq`` odd (write in progress), then stamp and payload (and, on a weakly ordered
CPU, a CRC-32 over ``(final even seq, stamp, payload)``), then ``seq`` even. A reader copies ``seq``,
copies the body, copies ``seq`` again, and accepts the copy only if both sequence reads are equal and
even (*and*, when the segment carries CRCs, the CRC of what it copied matches); otherwise it retries,
at most ``max_retries`` times, and then returns its last accepted sample (whose age keeps growing).
It never waits on the writer.

CPython has no atomics or memory fences, so the guarantee is built on two independent checks:

* **Sequence (exact on x86 / TSO).** Every Python-level store or copy is a separate C call, so the
  C compiler cannot move stores across them, and on a total-store-order CPU other cores see stores in
  program order and loads are not reordered with older loads. Then ``seq`` equal and even before and
  after the copy proves no write overlapped it: the classic seqlock argument. A payload copy may be a
  ``rep movs`` whose own stores are unordered, but the Intel SDM (vol. 3A, 8.2.4 "Out-of-order stores
  for string operations") guarantees string operations are not reordered with other stores, and the
  sequence number is always a separate 8-byte store.
* **CRC-32 over (seq, stamp, payload) (weakly ordered CPUs: ARM on a Pi).** ARM may make stores visible
  and satisfy loads out of program order, so equal sequence numbers alone prove nothing there. A copy
  mixing two writes (or a sequence number with the wrong write's data) passes only if the CRC collides:
  probability 2**-32 for a read that has already overlapped a write *and* fooled the sequence check.
  The sequence number is inside the CRC, so a fresh ``seq`` next to an old payload is caught too.

Every store of a sequence number is one slice assignment of 8 packed bytes (one aligned 8-byte copy),
never ``struct.pack_into``: that zero-fills its target before it stores the value (CPython's
``s_pack_internal`` starts with a ``memset``), so a reader could see the number pass through 0.

The CRC is written and checked only where it is needed: ``checksum=None`` (the default) turns it on
everywhere except on x86, where it would only add a third of the write's cost (the handoff's latency)
for nothing. The writer records its choice in the segment header, and readers follow it.
"""

from __future__ import annotations

import math
import os
import re
import struct
import warnings
import zlib
from typing import Iterable, Mapping, Sequence

from edge.clock import Clock, MonotonicClock
from edge.control.handoff.segment import (
    CRC,
    FLAG_CRC,
    KIND_SLOT,
    SEQ,
    Header,
    Segment,
    attach_segment,
    cells_offset,
    check_name,
    create_segment,
    layout_error,
    pid_alive,
)
from edge.errors import EdgeValueError, InitialisationError, OperationError
from edge.lifecycle import Closing

__all__ = ["Sample", "ReaderStats", "SlotWriter", "SlotReader", "read_cell", "checksum_wanted"]

# CPUs with total store order, where the sequence check alone is exact (see the module docstring)
_TSO_MACHINES = frozenset({"x86_64", "amd64", "i386", "i486", "i586", "i686", "x86"})
_peek_seq = SEQ.unpack_from  # a load only (unlike pack_into, which zero-fills before it stores)
_new_sample = object.__new__
_crc32 = zlib.crc32
_FIELD_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_lseek, _SEEK_END = os.lseek, os.SEEK_END  # the truncation check (segment module docstring)


def checksum_wanted(checksum: bool | None) -> bool:
    """The writer's CRC choice: explicit, or (None) on unless this CPU is total-store-ordered."""
    if checksum is None:
        import platform

        return platform.machine().lower() not in _TSO_MACHINES
    return bool(checksum)


class Sample:
    """One value read from a slot: ``seq`` (1 for the first write, 0 if none yet), the writer's
    ``stamp_s`` (clock seconds), ``age_s`` (reader's now − stamp; ``inf`` if nothing written) and
    ``values`` (floats in field order). ``sample["roll_rad"]`` reads a field by name."""

    __slots__ = ("seq", "stamp_s", "age_s", "values", "_index")

    def __init__(self, seq: int, stamp_s: float, age_s: float, values: tuple, index: Mapping[str, int]):
        self.seq = seq
        self.stamp_s = stamp_s
        self.age_s = age_s
        self.values = values
        self._index = index

    @property
    def valid(self) -> bool:
        """True once the writer has written at least once."""
        return self.seq > 0

    @property
    def finite(self) -> bool:
        """True if every value is finite (NaN/inf count as a lost estimate)."""
        return all(map(math.isfinite, self.values))

    @property
    def fields(self) -> tuple[str, ...]:
        return tuple(self._index)

    def __getitem__(self, field: str) -> float:
        try:
            return self.values[self._index[field]]
        except KeyError:
            raise KeyError(f"no field {field!r} in this slot; fields are {list(self._index)}") from None

    def as_dict(self) -> dict[str, float]:
        return dict(zip(self._index, self.values, strict=True))

    def __repr__(self) -> str:
        vals = ", ".join(f"{k}={v:.6g}" for k, v in zip(self._index, self.values, strict=True))
        return f"Sample(seq={self.seq}, age_s={self.age_s:.6f}, {vals})"


class ReaderStats:
    """Counters of one reader: accepted ``reads``, ``retries`` (a write overlapped the copy),
    ``crc_rejects`` (equal sequence numbers but a bad CRC: only expected on weakly ordered CPUs) and
    ``fallbacks`` (gave up after ``max_retries`` and returned the previous sample)."""

    __slots__ = ("reads", "retries", "crc_rejects", "fallbacks")

    def __init__(self) -> None:
        self.reads = self.retries = self.crc_rejects = self.fallbacks = 0

    def as_dict(self) -> dict[str, int]:
        return {k: getattr(self, k) for k in self.__slots__}

    def __repr__(self) -> str:
        return "ReaderStats(" + ", ".join(f"{k}={v}" for k, v in self.as_dict().items()) + ")"


def read_cell(buf: memoryview, off: int, body: slice, max_retries: int, stats: ReaderStats, checksum: bool,
              seq_raw: int) -> tuple[int, bytes] | None:
    """Seqlock read of the cell at ``off`` (the protocol in the module docstring), never waiting.

    ``body`` slices the bytes after the sequence word (crc, pad, stamp, payload); ``seq_raw`` is the
    sequence word the caller has just loaded from ``off`` (the first attempt's). Returns (the raw,
    even sequence word, a copy of the body), with ``seq_raw == 0`` for a cell never written (nothing
    to check), or None when ``max_retries + 1`` attempts all overlapped a write or failed the CRC.
    Counts retries, CRC rejects and fallbacks in ``stats`` (the caller counts the read it accepts)."""
    attempts_left = max_retries
    while True:
        if seq_raw & 1:  # odd: a write is in progress
            stats.retries += 1
        else:
            cell = buf[body].tobytes()
            if _peek_seq(buf, off)[0] != seq_raw:
                stats.retries += 1
            elif seq_raw == 0:  # never written: nothing to check
                return seq_raw, cell
            elif checksum and _crc32(memoryview(cell)[8:], _crc32(SEQ.pack(seq_raw))) != CRC.unpack_from(cell, 0)[0]:
                stats.crc_rejects += 1
            else:
                return seq_raw, cell
        if attempts_left == 0:
            stats.fallbacks += 1
            return None
        attempts_left -= 1
        seq_raw = _peek_seq(buf, off)[0]


# ----------------------------------------------------------------------------------------------------
# The latest-value slot: named float fields
# ----------------------------------------------------------------------------------------------------


def _check_fields(fields: Iterable[str]) -> tuple[str, ...]:
    if isinstance(fields, str):
        fields = (fields,)
    names = tuple(fields)
    if not names:
        raise EdgeValueError("a slot needs at least one field name, got none (e.g. fields=('angle_rad',))")
    for n in names:
        if not isinstance(n, str) or not _FIELD_RE.match(n):
            raise EdgeValueError(f"field names must be identifiers like 'roll_rad', got {n!r}")
    if len(set(names)) != len(names):
        raise EdgeValueError(f"field names must be unique, got {list(names)}")
    return names


def _slot_fields(header: Header, name: str) -> tuple[str, ...]:
    """The field names a slot's description records, checked against its payload size."""
    fields = header.meta.get("fields")
    if (not isinstance(fields, list) or not fields or len(set(map(str, fields))) != len(fields)
            or not all(isinstance(f, str) and _FIELD_RE.match(f) for f in fields)):
        raise layout_error(name, f"its description's 'fields' must be a list of unique identifiers, got {fields!r:.80}")
    if header.payload != 8 * len(fields):
        raise layout_error(name, f"its payload of {header.payload} bytes does not hold its {len(fields)} "
                                 f"float64 fields ({8 * len(fields)} bytes)")
    return tuple(fields)


class SlotWriter(Closing):
    """The single writer of a latest-value slot holding named float64 ``fields``.

    ``name=None`` draws a collision-free name (``writer.name``: hand it to the readers). The writer
    owns the segment: :meth:`close` unmaps it and unlinks it (``unlink=False`` to leave it for a
    successor writer). ``stamp_s`` defaults to ``clock.now()`` (``time.monotonic()`` domain on a
    device, so other processes can age it); pass the capture time of the data it was computed from
    to make ``age_s`` the age of the measurement, not of the inference result. ``checksum``: write a
    CRC-32 with every value (None: only on CPUs that are not total-store-ordered, see the module
    docstring; True forces it, e.g. to test the ARM path on x86). ``check_size``: check before each
    write that no other process truncated the segment (about 1 µs; see the segment module's docstring).

    Example::

        with SlotWriter(("angle_rad",), name="edge_angle") as w:
            w.write(angle_rad=0.05)
    """

    def __init__(self, fields: Sequence[str], name: str | None = None, *, clock: Clock | None = None,
                 label: str = "slot", checksum: bool | None = None, check_size: bool = True):
        self._seg: Segment | None = None
        self.fields = _check_fields(fields)
        self._index = {f: i for i, f in enumerate(self.fields)}
        self._clock = clock if clock is not None else MonotonicClock()
        self._body = struct.Struct(f"<d{len(self.fields)}d")
        self._seq = 0
        self.checksum = checksum_wanted(checksum)
        meta = {"fields": list(self.fields)}
        flags = FLAG_CRC if self.checksum else 0
        self._seg = create_segment(name, label, KIND_SLOT, 8 * len(self.fields), 1, meta, flags)
        self._buf: memoryview | None = self._seg.buf  # None once closed; the hot path's one check
        self._fd = self._seg.fd if check_size else -1  # -1: no truncation check
        self._need = len(self._buf)
        self._now = self._clock.now
        self._pack_body = self._body.pack
        self.name = self._seg.name
        self._off = cells_offset(meta)
        self._seq_slice = slice(self._off, self._off + 8)
        self._next_seq_bytes = (SEQ.pack(1), SEQ.pack(2))  # (odd, even) words of the next write
        self._body_slice = slice(self._off + 16, self._off + 16 + self._body.size)

    @property
    def seq(self) -> int:
        """How many values have been written."""
        return self._seq

    def write(self, _values: Sequence[float] | Mapping[str, float] | None = None, *, stamp_s: float | None = None,
              **fields: float) -> int:
        """Publish one value: a sequence in field order, a mapping, or keyword fields (all required).
        Returns the new sequence number."""
        if _values is None:
            _values = fields
        if isinstance(_values, Mapping):
            try:
                vals = [float(_values[f]) for f in self.fields]
            except KeyError as exc:
                raise EdgeValueError(f"write() needs every field {list(self.fields)}, missing {exc}") from None
            if len(_values) != len(self.fields):
                extra = sorted(set(_values) - set(self.fields))
                raise EdgeValueError(f"write() got unknown fields {extra}; this slot has {list(self.fields)}")
        else:
            vals = [float(v) for v in _values]
            if len(vals) != len(self.fields):
                raise EdgeValueError(f"write() needs {len(self.fields)} values {list(self.fields)}, got {len(vals)}")
        return self.write_values(vals, stamp_s)

    def write_values(self, values: Sequence[float], stamp_s: float | None = None) -> int:
        """Fast path: ``values`` already in field order and of the right length (``struct`` checks
        count and type before anything reaches shared memory). Inlined: it is the writer's hot path."""
        # Every attribute touched here is a cache miss right after the process slept or computed,
        # each worth a microsecond on a VM: the path reads as few of them as it can.
        buf = self._buf
        if buf is None:
            raise OperationError(f"slot writer {getattr(self, 'name', '?')!r} is closed; create a new SlotWriter")
        if self._fd >= 0 and _lseek(self._fd, 0, _SEEK_END) < self._need:
            raise self._seg.truncated(self._need)
        # Packed to bytes before the first store: a bad value raises with shared memory untouched.
        body = self._pack_body(self._now() if stamp_s is None else stamp_s, *values)
        seq = self._seq + 1
        odd, even = self._next_seq_bytes
        seq_sl = self._seq_slice
        if self.checksum:
            crc = _crc32(body, _crc32(even))
            buf[seq_sl] = odd  # odd: write in progress
            buf[self._body_slice] = body
            CRC.pack_into(buf, self._off + 8, crc)  # zero-fills first: harmless, inside the odd window
            buf[seq_sl] = even  # even: published
        else:  # x86: the three stores alone (each cold C call costs microseconds right after a sleep)
            buf[seq_sl] = odd
            buf[self._body_slice] = body
            buf[seq_sl] = even
        self._seq = seq
        # The next write's sequence words, packed now: off the path from stamp to published value.
        self._next_seq_bytes = (SEQ.pack((seq << 1) + 1), SEQ.pack((seq << 1) + 2))
        return seq

    def close(self, unlink: bool = True) -> None:
        """Unmap and (by default) unlink the segment. ``unlink=False`` leaves it, last value included,
        for a successor writer (nothing then removes it at exit: :func:`sweep_stale_segments` does,
        once this process is gone). Safe to call twice."""
        seg, self._seg, self._buf = self._seg, None, None
        if seg is not None:
            seg.release(unlink)

    def __del__(self) -> None:
        if getattr(self, "_seg", None) is not None:
            warnings.warn(f"SlotWriter {self.name!r} was not closed; closing it", ResourceWarning, stacklevel=1)
            self.close()

    def __repr__(self) -> str:
        return f"SlotWriter(name={self.name!r}, fields={self.fields}, seq={self._seq})"


class SlotReader(Closing):
    """A reader of a latest-value slot, in any process. :meth:`read` never blocks.

    ``fields``, if given, must match the writer's (a guard against wiring the wrong slot).
    ``max_retries`` bounds the work of one read when it keeps overlapping writes; after that the
    previous sample is returned again (its ``age_s`` growing), counted in ``stats.fallbacks``.
    ``check_size``: check before each read that no other process truncated the segment, which would
    otherwise kill this process with SIGBUS (about 1 µs; see the segment module's docstring).

    Example::

        reader = SlotReader("edge_angle")
        s = reader.read()
        if s.age_s < 0.03: angle = s["angle_rad"]
    """

    def __init__(self, name: str, *, clock: Clock | None = None, fields: Sequence[str] | None = None,
                 max_retries: int = 32, check_size: bool = True):
        self._seg: Segment | None = None
        self.name = check_name(name)
        self._clock = clock if clock is not None else MonotonicClock()
        if max_retries < 0:
            raise EdgeValueError(f"max_retries must be >= 0, got {max_retries}")
        self.max_retries = int(max_retries)
        self.stats = ReaderStats()
        self._check_size = check_size
        seg, header = attach_segment(self.name, KIND_SLOT, f"no shared-memory slot named {name!r}; start the "
                                                           "writer first and pass the name it reports")
        try:
            self.fields = _slot_fields(header, name)
            if fields is not None and tuple(_check_fields(fields)) != self.fields:
                raise InitialisationError(f"slot {name!r} has fields {list(self.fields)}, expected {list(fields)}")
        except BaseException:
            seg.close()
            raise
        self._now = self._clock.now
        self._index = {f: i for i, f in enumerate(self.fields)}
        self._body = struct.Struct(f"<d{len(self.fields)}d")
        self._body_len = 8 + self._body.size  # crc + pad + stamp + payload
        self._adopt(seg, header)
        nan = (math.nan,) * len(self.fields)
        self._last_raw = 0  # the raw (even) sequence number of the value accepted last; 0: none yet
        self._last_seq = 0
        self._last_stamp = -math.inf
        self._last_values: tuple = nan

    def _adopt(self, seg: Segment, header: Header) -> None:
        """Read from ``seg`` (just attached, its header checked) from now on."""
        self._seg = seg
        self._buf: memoryview | None = seg.buf  # None once closed
        self.writer_pid, self._token = header.writer_pid, header.token
        self.checksum = bool(header.flags & FLAG_CRC)  # the writer's choice (see the module docstring)
        self._off = header.cells_at
        self._body_slice = slice(self._off + 8, self._off + 8 + self._body_len)
        self._fd = seg.fd if self._check_size else -1  # -1: no truncation check
        self._need = header.size

    def read(self) -> Sample:
        """The newest consistent value and its age. Before the first write: ``seq == 0``, values NaN,
        ``age_s == inf``. Never waits: at most ``max_retries + 1`` copies of a few dozen bytes, and
        only one 8-byte load when nothing was written since the last read (a polling loop's usual case)."""
        buf = self._buf
        if buf is None:
            raise OperationError(f"slot reader {self.name!r} is closed; attach a new SlotReader")
        if self._fd >= 0 and _lseek(self._fd, 0, _SEEK_END) < self._need:
            raise self._seg.truncated(self._need)
        off = self._off
        stats = self.stats
        seq1 = _peek_seq(buf, off)[0]
        if seq1 == self._last_raw:
            # Same even sequence number as the value accepted last: one writer, strictly increasing
            # numbers, so the slot still holds exactly that value. Nothing to copy or check.
            stats.reads += 1
        else:
            # read_cell, inlined: the control loop's hot path (a full read costs a third more through the
            # call). test_seqlock_handoff.py holds the two copies to the same behaviour.
            attempts_left = self.max_retries
            while True:
                if seq1 & 1:  # odd: a write is in progress
                    stats.retries += 1
                else:
                    cell = buf[self._body_slice].tobytes()
                    if _peek_seq(buf, off)[0] != seq1:
                        stats.retries += 1
                    elif seq1 == 0:  # never written (a fresh segment after reconnect())
                        stats.reads += 1
                        break
                    elif (self.checksum
                          and _crc32(memoryview(cell)[8:], _crc32(SEQ.pack(seq1))) != CRC.unpack_from(cell, 0)[0]):
                        stats.crc_rejects += 1
                    else:
                        stats.reads += 1
                        unpacked = self._body.unpack_from(cell, 8)
                        self._last_raw, self._last_seq, self._last_stamp, self._last_values = (
                            seq1, seq1 >> 1, unpacked[0], unpacked[1:])
                        break
                if attempts_left == 0:
                    stats.fallbacks += 1
                    break
                attempts_left -= 1
                seq1 = _peek_seq(buf, off)[0]
        # Sample built field by field: skips the __init__ call, a third of a poll's cost
        s = _new_sample(Sample)
        s.seq = self._last_seq
        s.stamp_s = stamp = self._last_stamp
        s.age_s = self._now() - stamp
        s.values = self._last_values
        s._index = self._index
        return s

    def read_new(self, after_seq: int) -> Sample | None:
        """The newest value if its ``seq`` is above ``after_seq``, else None. Checks the sequence
        number first (one 8-byte copy), so polling for new data is cheap."""
        buf = self._buf
        if buf is None:
            raise OperationError(f"slot reader {self.name!r} is closed; attach a new SlotReader")
        if self._fd >= 0 and _lseek(self._fd, 0, _SEEK_END) < self._need:
            raise self._seg.truncated(self._need)
        raw = _peek_seq(buf, self._off)[0]
        if raw >> 1 <= after_seq:  # nothing newer published (an odd value is still being written)
            return None
        s = self.read()
        return s if s.seq > after_seq else None

    def writer_alive(self) -> bool:
        """Whether the writer process still exists (a diagnostic; :attr:`Sample.age_s` is the signal to act on)."""
        return pid_alive(self.writer_pid)

    def reconnect(self) -> bool:
        """Attach to a *new* segment under this name (a restarted writer), if there is one.

        A reader keeps the mapping it attached to, so after its writer died and a new writer re-created
        the name, only this call sees the new data. Call it while the estimate is lost; it is cheap
        (one ``shm_open``) and returns True when it switched. The last sample (and its age) carries over.
        """
        if self._seg is None:
            raise OperationError(f"slot reader {self.name!r} is closed; attach a new SlotReader")
        try:
            seg, header = attach_segment(self.name, KIND_SLOT, None)
        except (FileNotFoundError, ValueError):
            return False
        try:
            if header.token == self._token:
                seg.close()
                return False
            fields = _slot_fields(header, self.name)
            if fields != self.fields:
                raise InitialisationError(
                    f"slot {self.name!r} was re-created with fields {list(fields)}, expected {list(self.fields)}")
        except InitialisationError:
            seg.close()
            raise
        old = self._seg
        self._adopt(seg, header)
        old.close()
        self._last_raw = 0  # the new writer counts from 1 again
        return True

    def close(self) -> None:
        """Unmap (never unlinks: the writer owns the segment). Safe to call twice."""
        seg, self._seg, self._buf = self._seg, None, None
        if seg is not None:
            seg.close()

    def __repr__(self) -> str:
        return f"SlotReader(name={self.name!r}, fields={self.fields})"
