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

Lifecycle: the writer owns the segment (``create``); Python's resource tracker unlinks it if the writer
process dies without unlinking, and :func:`sweep_stale_segments` removes edge segments whose writer pid
is dead (for the case where the tracker died too). Readers attach *untracked*, so a reader exiting never
destroys the writer's segment. A writer dying mid-write leaves ``seq`` odd: readers keep returning their
last good sample, its age growing. Names are random by default; a fixed name held by a dead writer is
reclaimed, one held by a live writer is refused.
"""

from __future__ import annotations

import json
import math
import os
import re
import secrets
import struct
import sys
import warnings
import zlib
from typing import Iterable, Mapping, Sequence

import numpy as np

from edge.clock import Clock, MonotonicClock
from edge.errors import EdgeValueError, InitialisationError, OperationError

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

NAME_PREFIX = "edge_"
_MAGIC = b"EDGESHM1"
_VERSION = 2  # 2: the flags word (checksummed or not)
_KIND_SLOT = 1
_KIND_RING = 2
_FLAG_CRC = 1  # cells carry a CRC-32 that readers check
# CPUs with total store order, where the sequence check alone is exact (see the module docstring)
_TSO_MACHINES = frozenset({"x86_64", "amd64", "i386", "i486", "i586", "i686", "x86"})
# magic, version, kind, writer_pid, payload_bytes, n_cells, meta_len, cell_stride, incarnation token, flags
_HEADER = struct.Struct("<8sIIQIIIIQI")
_HEADER_BYTES = 64
_WRITER_PID_AT = 16
_META_MAX = 4096 - _HEADER_BYTES
_CELL_HEAD = 24  # seq u64, crc u32, pad u32, stamp f64
_SEQ = struct.Struct("<Q")
_peek_seq = _SEQ.unpack_from  # a load only (unlike pack_into, which zero-fills before it stores)
_new_sample = object.__new__
_NEVER_WRITTEN = bytes(8)
_CRC = struct.Struct("<I")
_STAMP = struct.Struct("<d")
_crc32 = zlib.crc32
_NAME_RE = re.compile(r"^[A-Za-z0-9_.\-]{1,120}$")
_FIELD_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def _align64(n: int) -> int:
    return (n + 63) // 64 * 64


def _checksum_wanted(checksum: bool | None) -> bool:
    """The writer's CRC choice: explicit, or (None) on unless this CPU is total-store-ordered."""
    if checksum is None:
        import platform

        return platform.machine().lower() not in _TSO_MACHINES
    return bool(checksum)


# ----------------------------------------------------------------------------------------------------
# The shared-memory segment: create (tracked, owner) or attach (untracked, reader)
# ----------------------------------------------------------------------------------------------------


class _Segment:
    """A mapped shared-memory segment. ``owner`` segments were created here and are unlinked by us."""

    def __init__(self) -> None:
        self.name: str = ""
        self.buf: memoryview | None = None
        self.owner = False
        self._shm = None  # multiprocessing.shared_memory.SharedMemory (created or attached on >= 3.13)
        self._mmap = None  # mmap.mmap for an untracked attach on < 3.13
        self._fd = -1

    @classmethod
    def create(cls, name: str, size: int) -> "_Segment":
        from multiprocessing import shared_memory

        seg = cls()
        # Tracked by the resource tracker on purpose: if this process dies, the tracker unlinks it.
        seg._shm = shared_memory.SharedMemory(name=name, create=True, size=size)
        seg.name = name
        seg.buf = seg._shm.buf
        seg.owner = True
        return seg

    @classmethod
    def attach(cls, name: str) -> "_Segment":
        seg = cls()
        seg.name = name
        try:
            if sys.version_info >= (3, 13):
                from multiprocessing import shared_memory

                seg._shm = shared_memory.SharedMemory(name=name, track=False)
                seg.buf = seg._shm.buf
            else:
                # Before 3.13 SharedMemory(name) registers the segment with this process's resource
                # tracker, which then unlinks the *writer's* segment when this reader exits (and
                # unregistering afterwards corrupts a tracker shared with the writer). Map it directly.
                import mmap

                import _posixshmem  # CPython's own shm_open binding, used by multiprocessing.shared_memory

                seg._fd = _posixshmem.shm_open("/" + name, os.O_RDWR, mode=0o600)
                size = os.fstat(seg._fd).st_size
                if size <= 0:
                    raise FileNotFoundError(f"shared memory segment {name!r} is empty (being created?)")
                seg._mmap = mmap.mmap(seg._fd, size)
                os.close(seg._fd)  # mmap keeps its own duplicate of the descriptor
                seg._fd = -1
                seg.buf = memoryview(seg._mmap)
        except BaseException:
            seg.close()
            raise
        return seg

    def close(self) -> None:
        if self.buf is not None and self._shm is None:
            self.buf.release()
        self.buf = None
        if self._shm is not None:
            try:
                self._shm.close()
            except BufferError:  # a caller still holds a view into the buffer; the OS unmaps at exit
                pass
            # keep _shm so unlink() still works
        if self._mmap is not None:
            try:
                self._mmap.close()
            except BufferError:
                pass
            self._mmap = None
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def release(self, unlink: bool) -> None:
        """A writer's close: unmap, then unlink, or (``unlink=False``) mark the writer gone and leave
        the segment, last value included, for a successor."""
        if not unlink and self.buf is not None:
            _SEQ.pack_into(self.buf, _WRITER_PID_AT, 0)  # no live writer: a successor may take the name
        self.close()
        if unlink:
            self.unlink()
        else:
            self.untrack()

    def untrack(self) -> None:
        """Leave the segment behind on purpose: stop the resource tracker from unlinking it at exit."""
        if self.owner and self._shm is not None:
            from multiprocessing import resource_tracker

            resource_tracker.unregister(self._shm._name, "shared_memory")
            self._shm = None

    def unlink(self) -> None:
        if self.owner and self._shm is not None:
            shm, self._shm = self._shm, None
            try:
                shm.unlink()  # also unregisters it from the resource tracker
            except FileNotFoundError:
                pass


def _shm_unlink(name: str) -> None:
    """Remove a segment name we do not own (reclaiming a dead writer's segment)."""
    try:
        import _posixshmem

        _posixshmem.shm_unlink("/" + name)
    except FileNotFoundError:
        pass


def _pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # exists, owned by someone else
    try:  # a killed but unreaped child is a zombie: it will never write again
        with open(f"/proc/{pid}/stat", "rb") as f:
            state = f.read().rsplit(b")", 1)[1].split()[0]
        return state != b"Z"
    except (OSError, IndexError):
        return True


def _check_name(name: str) -> str:
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise EdgeValueError(
            f"shared-memory name must be 1-120 characters of [A-Za-z0-9_.-], got {name!r}; "
            "pass name=None for a collision-free random name"
        )
    return name


def _new_name(label: str) -> str:
    label = re.sub(r"[^A-Za-z0-9]", "", label)[:24] or "slot"
    return f"{NAME_PREFIX}{label}_{os.getpid()}_{secrets.token_hex(4)}"


def _read_header(buf: memoryview, name: str) -> tuple[int, int, int, int, int, dict, int, int]:
    if len(buf) < _HEADER_BYTES:
        raise InitialisationError(f"shared memory {name!r} is {len(buf)} bytes, too small for an edge slot")
    magic, version, kind, pid, payload, n_cells, meta_len, stride, token, flags = _HEADER.unpack_from(buf, 0)
    if magic != _MAGIC:
        raise InitialisationError(
            f"shared memory {name!r} is not an edge handoff segment (magic {magic!r}, expected {_MAGIC!r}); "
            "check the name the writer printed"
        )
    if version != _VERSION:
        raise InitialisationError(
            f"shared memory {name!r} has layout version {version}, this edge reads {_VERSION}; "
            "run the same edge version in writer and reader"
        )
    meta = json.loads(bytes(buf[_HEADER_BYTES:_HEADER_BYTES + meta_len]).decode("utf-8"))
    return kind, pid, payload, n_cells, stride, meta, token, flags


def _create_segment(name: str | None, label: str, kind: int, payload: int, n_cells: int, meta: dict, flags: int) -> _Segment:
    meta_bytes = json.dumps(meta, separators=(",", ":")).encode("utf-8")
    if len(meta_bytes) > _META_MAX:
        raise EdgeValueError(f"slot description is {len(meta_bytes)} bytes, at most {_META_MAX}; use fewer/shorter fields")
    stride = _align64(_CELL_HEAD + payload)
    cells_at = _align64(_HEADER_BYTES + len(meta_bytes))
    size = cells_at + stride * n_cells
    explicit = name is not None
    for attempt in range(3):
        seg_name = _check_name(name) if explicit else _new_name(label)
        try:
            seg = _Segment.create(seg_name, size)
            break
        except FileExistsError:
            if not explicit:
                continue  # random-name collision: draw another
            _reclaim_or_refuse(seg_name)
    else:
        raise InitialisationError(f"could not create shared memory {name!r} after 3 attempts; another writer keeps creating it")
    buf = seg.buf
    buf[_HEADER_BYTES:_HEADER_BYTES + len(meta_bytes)] = meta_bytes
    # Magic last: a reader attaching during creation sees "not an edge segment yet", never a half header.
    token = secrets.randbits(64)  # tells a re-created segment of the same name from the old one
    _HEADER.pack_into(buf, 0, b"\0" * 8, _VERSION, kind, os.getpid(), payload, n_cells, len(meta_bytes), stride, token, flags)
    buf[0:8] = _MAGIC
    return seg


def _reclaim_or_refuse(name: str) -> None:
    try:
        seg = _Segment.attach(name)
    except FileNotFoundError:
        return  # vanished meanwhile: just retry
    try:
        try:
            _, pid, *_ = _read_header(seg.buf, name)
        except InitialisationError as exc:
            raise InitialisationError(
                f"cannot create shared memory {name!r}: a segment of that name exists and {exc}. "
                "Choose another name, or remove /dev/shm/" + name + " if you know it is stale"
            ) from None
        if _pid_alive(pid):
            raise InitialisationError(
                f"cannot create shared memory {name!r}: writer pid {pid} is alive and owns it; "
                "a slot has exactly one writer. Stop that process or use another name"
            )
    finally:
        seg.close()
    _shm_unlink(name)  # dead writer: reclaim its name


def sweep_stale_segments(prefix: str = NAME_PREFIX, shm_dir: str = "/dev/shm") -> list[str]:
    """Unlink edge handoff segments whose writer process is dead; returns the names removed.

    Normally the writer unlinks its segment, or Python's resource tracker does when the writer dies.
    This covers the rest (the tracker killed too, e.g. ``kill -9`` of a whole process group).
    Linux only (it lists ``/dev/shm``); elsewhere it returns an empty list.
    """
    removed: list[str] = []
    try:
        entries = os.listdir(shm_dir)
    except OSError:
        return removed
    for entry in entries:
        if not entry.startswith(prefix):
            continue
        try:
            seg = _Segment.attach(entry)
        except (OSError, ValueError):
            continue
        try:
            _, pid, *_ = _read_header(seg.buf, entry)
        except (InitialisationError, ValueError):
            continue
        finally:
            seg.close()
        if not _pid_alive(pid):
            _shm_unlink(entry)
            removed.append(entry)
    return removed


# ----------------------------------------------------------------------------------------------------
# Samples and the seqlock read/write primitive (shared by slot and ring)
# ----------------------------------------------------------------------------------------------------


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
        return dict(zip(self._index, self.values))

    def __repr__(self) -> str:
        vals = ", ".join(f"{k}={v:.6g}" for k, v in zip(self._index, self.values))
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


def _read_cell(buf: memoryview, off: int, body_len: int, max_retries: int, stats: ReaderStats, checksum: bool = True) -> tuple[bytes, bytes] | None:
    """Seqlock read of one cell (the protocol in the module docstring): returns (seq bytes, crc+pad+stamp+payload copy) or None if no
    consistent copy was had within ``max_retries`` attempts. Never waits. ``body_len``: bytes after
    the sequence number (crc, pad, stamp, payload)."""
    end = off + 8 + body_len
    for _ in range(max_retries + 1):
        seq1 = buf[off:off + 8].tobytes()
        if seq1[0] & 1:  # little-endian: low bit in the first byte; odd = write in progress
            stats.retries += 1
            continue
        body = buf[off + 8:end].tobytes()
        seq2 = buf[off:off + 8].tobytes()
        if seq1 != seq2:
            stats.retries += 1
            continue
        if seq1 == b"\0" * 8:
            return seq1, body  # never written; nothing to check
        if checksum and zlib.crc32(memoryview(body)[8:], zlib.crc32(seq1)) != _CRC.unpack_from(body, 0)[0]:
            stats.crc_rejects += 1
            continue
        return seq1, body
    stats.fallbacks += 1
    return None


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


class SlotWriter:
    """The single writer of a latest-value slot holding named float64 ``fields``.

    ``name=None`` draws a collision-free name (``writer.name``: hand it to the readers). The writer
    owns the segment: :meth:`close` unmaps it and unlinks it (``unlink=False`` to leave it for a
    successor writer). ``stamp_s`` defaults to ``clock.now()`` (``time.monotonic()`` domain on a
    device, so other processes can age it); pass the capture time of the data it was computed from
    to make ``age_s`` the age of the measurement, not of the inference result. ``checksum``: write a
    CRC-32 with every value (None: only on CPUs that are not total-store-ordered, see the module
    docstring; True forces it, e.g. to test the ARM path on x86).

    Example::

        with SlotWriter(("angle_rad",), name="edge_angle") as w:
            w.write(angle_rad=0.05)
    """

    def __init__(self, fields: Sequence[str], name: str | None = None, *, clock: Clock | None = None, label: str = "slot",
                 checksum: bool | None = None):
        self._seg: _Segment | None = None
        self.fields = _check_fields(fields)
        self._index = {f: i for i, f in enumerate(self.fields)}
        self._clock = clock if clock is not None else MonotonicClock()
        self._body = struct.Struct(f"<d{len(self.fields)}d")
        self._seq = 0
        self.checksum = _checksum_wanted(checksum)
        meta = {"fields": list(self.fields)}
        self._seg = _create_segment(name, label, _KIND_SLOT, 8 * len(self.fields), 1, meta, _FLAG_CRC if self.checksum else 0)
        self._buf: memoryview | None = self._seg.buf  # None once closed; the hot path's one check
        self._now = self._clock.now
        self._pack_body = self._body.pack
        self.name = self._seg.name
        self._off = _align64(_HEADER_BYTES + len(json.dumps(meta, separators=(",", ":")).encode()))
        self._seq_slice = slice(self._off, self._off + 8)
        self._next_seq_bytes = (_SEQ.pack(1), _SEQ.pack(2))  # (odd, even) words of the next write
        self._body_slice = slice(self._off + 16, self._off + 16 + self._body.size)

    @property
    def seq(self) -> int:
        """How many values have been written."""
        return self._seq

    def write(self, _values: Sequence[float] | Mapping[str, float] | None = None, *, stamp_s: float | None = None, **fields: float) -> int:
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
        # Packed to bytes before the first store: a bad value raises with shared memory untouched.
        body = self._pack_body(self._now() if stamp_s is None else stamp_s, *values)
        seq = self._seq + 1
        odd, even = self._next_seq_bytes
        seq_sl = self._seq_slice
        if self.checksum:
            crc = _crc32(body, _crc32(even))
            buf[seq_sl] = odd  # odd: write in progress
            buf[self._body_slice] = body
            _CRC.pack_into(buf, self._off + 8, crc)  # zero-fills first: harmless, inside the odd window
            buf[seq_sl] = even  # even: published
        else:  # x86: the three stores alone (each cold C call costs microseconds right after a sleep)
            buf[seq_sl] = odd
            buf[self._body_slice] = body
            buf[seq_sl] = even
        self._seq = seq
        # The next write's sequence words, packed now: off the path from stamp to published value.
        self._next_seq_bytes = (_SEQ.pack((seq << 1) + 1), _SEQ.pack((seq << 1) + 2))
        return seq

    def _buffer(self) -> memoryview:
        if self._seg is None or self._seg.buf is None:
            raise OperationError(f"slot writer {getattr(self, 'name', '?')!r} is closed; create a new SlotWriter")
        return self._seg.buf

    def close(self, unlink: bool = True) -> None:
        """Unmap and (by default) unlink the segment. ``unlink=False`` leaves it, last value included,
        for a successor writer (nothing then removes it at exit: :func:`sweep_stale_segments` does,
        once this process is gone). Safe to call twice."""
        seg, self._seg, self._buf = self._seg, None, None
        if seg is not None:
            seg.release(unlink)

    def __enter__(self) -> "SlotWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        if getattr(self, "_seg", None) is not None:
            warnings.warn(f"SlotWriter {self.name!r} was not closed; closing it", ResourceWarning, stacklevel=1)
            self.close()

    def __repr__(self) -> str:
        return f"SlotWriter(name={self.name!r}, fields={self.fields}, seq={self._seq})"


class SlotReader:
    """A reader of a latest-value slot, in any process. :meth:`read` never blocks.

    ``fields``, if given, must match the writer's (a guard against wiring the wrong slot).
    ``max_retries`` bounds the work of one read when it keeps overlapping writes; after that the
    previous sample is returned again (its ``age_s`` growing), counted in ``stats.fallbacks``.

    Example::

        reader = SlotReader("edge_angle")
        s = reader.read()
        if s.age_s < 0.03: angle = s["angle_rad"]
    """

    def __init__(self, name: str, *, clock: Clock | None = None, fields: Sequence[str] | None = None, max_retries: int = 32):
        self._seg: _Segment | None = None
        self.name = _check_name(name)
        self._clock = clock if clock is not None else MonotonicClock()
        if max_retries < 0:
            raise EdgeValueError(f"max_retries must be >= 0, got {max_retries}")
        self.max_retries = int(max_retries)
        self.stats = ReaderStats()
        try:
            seg = _Segment.attach(self.name)
        except FileNotFoundError:
            raise InitialisationError(
                f"no shared-memory slot named {name!r}; start the writer first and pass the name it reports"
            ) from None
        try:
            kind, self.writer_pid, payload, _n, _stride, meta, self._token, flags = _read_header(seg.buf, name)
            if kind != _KIND_SLOT:
                raise InitialisationError(f"shared memory {name!r} is a frame ring, not a value slot; use FrameRingReader")
            self.fields = tuple(meta["fields"])
            if fields is not None and tuple(_check_fields(fields)) != self.fields:
                raise InitialisationError(f"slot {name!r} has fields {list(self.fields)}, expected {list(fields)}")
        except BaseException:
            seg.close()
            raise
        self._seg = seg
        self._buf: memoryview | None = seg.buf  # None once closed
        self._now = self._clock.now
        self.checksum = bool(flags & _FLAG_CRC)  # the writer's choice (see the module docstring)
        self._index = {f: i for i, f in enumerate(self.fields)}
        self._body = struct.Struct(f"<d{len(self.fields)}d")
        self._body_len = 8 + self._body.size  # crc + pad + stamp + payload
        self._off = _align64(_HEADER_BYTES + len(json.dumps(meta, separators=(",", ":")).encode()))
        self._body_slice = slice(self._off + 8, self._off + 8 + self._body_len)
        nan = (math.nan,) * len(self.fields)
        self._last_raw = 0  # the raw (even) sequence number of the value accepted last; 0: none yet
        self._last_seq = 0
        self._last_stamp = -math.inf
        self._last_values: tuple = nan

    def read(self) -> Sample:
        """The newest consistent value and its age. Before the first write: ``seq == 0``, values NaN,
        ``age_s == inf``. Never waits: at most ``max_retries + 1`` copies of a few dozen bytes, and
        only one 8-byte load when nothing was written since the last read (a polling loop's usual case)."""
        buf = self._buf
        if buf is None:
            raise OperationError(f"slot reader {self.name!r} is closed; attach a new SlotReader")
        off = self._off
        stats = self.stats
        seq1 = _peek_seq(buf, off)[0]
        if seq1 == self._last_raw:
            # Same even sequence number as the value accepted last: one writer, strictly increasing
            # numbers, so the slot still holds exactly that value. Nothing to copy or check.
            stats.reads += 1
        else:  # the seqlock read (see _read_cell), inlined: this is the control loop's hot path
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
                    elif self.checksum and _crc32(memoryview(cell)[8:], _crc32(_SEQ.pack(seq1))) != _CRC.unpack_from(cell, 0)[0]:
                        stats.crc_rejects += 1
                    else:
                        stats.reads += 1
                        unpacked = self._body.unpack_from(cell, 8)
                        self._last_raw, self._last_seq, self._last_stamp, self._last_values = seq1, seq1 >> 1, unpacked[0], unpacked[1:]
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
        raw = _peek_seq(buf, self._off)[0]
        if raw >> 1 <= after_seq:  # nothing newer published (an odd value is still being written)
            return None
        s = self.read()
        return s if s.seq > after_seq else None

    def writer_alive(self) -> bool:
        """Whether the writer process still exists (a diagnostic; :attr:`Sample.age_s` is the signal to act on)."""
        return _pid_alive(self.writer_pid)

    def reconnect(self) -> bool:
        """Attach to a *new* segment under this name (a restarted writer), if there is one.

        A reader keeps the mapping it attached to, so after its writer died and a new writer re-created
        the name, only this call sees the new data. Call it while the estimate is lost; it is cheap
        (one ``shm_open``) and returns True when it switched. The last sample (and its age) carries over.
        """
        if self._seg is None:
            raise OperationError(f"slot reader {self.name!r} is closed; attach a new SlotReader")
        try:
            seg = _Segment.attach(self.name)
        except (FileNotFoundError, ValueError):
            return False
        try:
            kind, pid, _payload, _n, _stride, meta, token, flags = _read_header(seg.buf, self.name)
            if token == self._token:
                seg.close()
                return False
            if kind != _KIND_SLOT or tuple(meta["fields"]) != self.fields:
                raise InitialisationError(
                    f"slot {self.name!r} was re-created with fields {meta.get('fields')}, expected {list(self.fields)}"
                )
        except InitialisationError:
            seg.close()
            raise
        old, self._seg, self._buf = self._seg, seg, seg.buf
        old.close()
        self.writer_pid, self._token = pid, token
        self.checksum = bool(flags & _FLAG_CRC)
        self._last_raw = 0  # the new writer counts from 1 again
        return True

    def close(self) -> None:
        """Unmap (never unlinks: the writer owns the segment). Safe to call twice."""
        seg, self._seg, self._buf = self._seg, None, None
        if seg is not None:
            seg.close()

    def __enter__(self) -> "SlotReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"SlotReader(name={self.name!r}, fields={self.fields})"


# ----------------------------------------------------------------------------------------------------
# The frame ring: the same protocol over N cells of one fixed-shape array
# ----------------------------------------------------------------------------------------------------


class Frame:
    """One frame read from a ring: ``seq`` (1-based write count), ``stamp_s``, ``age_s`` and ``data``
    (a read-only numpy array of the ring's shape and dtype, owned by this Frame)."""

    __slots__ = ("seq", "stamp_s", "age_s", "data")

    def __init__(self, seq: int, stamp_s: float, age_s: float, data: np.ndarray | None):
        self.seq, self.stamp_s, self.age_s, self.data = seq, stamp_s, age_s, data

    @property
    def valid(self) -> bool:
        return self.seq > 0 and self.data is not None

    def __repr__(self) -> str:
        shape = None if self.data is None else self.data.shape
        return f"Frame(seq={self.seq}, age_s={self.age_s:.6f}, shape={shape})"


class FrameRingWriter:
    """Single writer of a ring of ``cells`` frames of one ``shape``/``dtype`` (camera → inference).

    Each write goes to the next cell, so a reader copying the newest frame is not overwritten by the
    very next write (only by the one ``cells - 1`` later): with 3 cells a reader at least as fast as
    one frame period never retries. Frames are copied once into shared memory and once out.

    Example::

        ring = FrameRingWriter((64, 64, 3), np.uint8)
        ring.write(frame, stamp_s=capture_time_s)
    """

    def __init__(self, shape: Sequence[int], dtype=np.uint8, cells: int = 3, name: str | None = None, *, clock: Clock | None = None, label: str = "frames",
                 checksum: bool | None = None):
        self._seg: _Segment | None = None
        self.shape = tuple(int(s) for s in shape)
        self.dtype = np.dtype(dtype)
        if not self.shape or any(s <= 0 for s in self.shape):
            raise EdgeValueError(f"frame shape must be positive integers, got {shape}")
        if cells < 2:
            raise EdgeValueError(f"a frame ring needs at least 2 cells, got {cells}")
        self.cells = int(cells)
        self._clock = clock if clock is not None else MonotonicClock()
        self._nbytes = int(np.prod(self.shape)) * self.dtype.itemsize
        meta = {"shape": list(self.shape), "dtype": self.dtype.str}
        self.checksum = _checksum_wanted(checksum)  # as for SlotWriter
        self._seg = _create_segment(name, label, _KIND_RING, self._nbytes, self.cells, meta, _FLAG_CRC if self.checksum else 0)
        self.name = self._seg.name
        self._cells_at = _align64(_HEADER_BYTES + len(json.dumps(meta, separators=(",", ":")).encode()))
        self._stride = _align64(_CELL_HEAD + self._nbytes)
        self._seq = 0

    @property
    def seq(self) -> int:
        return self._seq

    def write(self, frame: np.ndarray, stamp_s: float | None = None) -> int:
        """Publish a frame (shape and dtype must match; it is copied). Returns its sequence number."""
        if self._seg is None or self._seg.buf is None:
            raise OperationError(f"frame ring {getattr(self, 'name', '?')!r} is closed")
        arr = np.asarray(frame)
        if arr.shape != self.shape or arr.dtype != self.dtype:
            raise EdgeValueError(f"frame must be {self.shape} {self.dtype}, got {arr.shape} {arr.dtype}")
        arr = np.ascontiguousarray(arr)
        stamp = self._clock.now() if stamp_s is None else float(stamp_s)
        seq = self._seq + 1
        off = self._cells_at + ((seq - 1) % self.cells) * self._stride
        buf = self._seg.buf
        seq_bytes = _SEQ.pack(2 * seq)
        stamp_bytes = _STAMP.pack(stamp)
        payload = memoryview(arr).cast("B")
        buf[off:off + 8] = _SEQ.pack(2 * seq - 1)  # a slice store, never pack_into (module docstring)
        buf[off + 16:off + 24] = stamp_bytes
        buf[off + 24:off + 24 + self._nbytes] = payload
        if self.checksum:
            _CRC.pack_into(buf, off + 8, zlib.crc32(payload, zlib.crc32(stamp_bytes, zlib.crc32(seq_bytes))))
        buf[off:off + 8] = seq_bytes
        self._seq = seq
        return seq

    def close(self, unlink: bool = True) -> None:
        """Unmap and (by default) unlink the ring (see :meth:`SlotWriter.close`). Safe to call twice."""
        seg, self._seg = self._seg, None
        if seg is not None:
            seg.release(unlink)

    def __enter__(self) -> "FrameRingWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        if getattr(self, "_seg", None) is not None:
            self.close()


class FrameRingReader:
    """Reader of a :class:`FrameRingWriter` ring: :meth:`latest` returns the newest consistent frame,
    never blocking; :meth:`read_new` returns it only if it is newer than the last one returned."""

    def __init__(self, name: str, *, clock: Clock | None = None, max_retries: int = 8):
        self._seg: _Segment | None = None
        self.name = _check_name(name)
        self._clock = clock if clock is not None else MonotonicClock()
        self.max_retries = int(max_retries)
        self.stats = ReaderStats()
        try:
            seg = _Segment.attach(self.name)
        except FileNotFoundError:
            raise InitialisationError(f"no frame ring named {name!r}; start the camera process first") from None
        try:
            kind, self.writer_pid, nbytes, n_cells, stride, meta, _token, flags = _read_header(seg.buf, name)
            if kind != _KIND_RING:
                raise InitialisationError(f"shared memory {name!r} is a value slot, not a frame ring; use SlotReader")
        except BaseException:
            seg.close()
            raise
        self._seg = seg
        self.checksum = bool(flags & _FLAG_CRC)
        self.shape = tuple(meta["shape"])
        self.dtype = np.dtype(meta["dtype"])
        self.cells = n_cells
        self._nbytes = nbytes
        self._stride = stride
        self._cells_at = _align64(_HEADER_BYTES + len(json.dumps(meta, separators=(",", ":")).encode()))
        self._last = Frame(0, -math.inf, math.inf, None)

    def latest(self) -> Frame:
        """The newest consistent frame (or the previous one if every attempt overlapped a write)."""
        seg = self._seg
        if seg is None or seg.buf is None:
            raise OperationError(f"frame ring reader {self.name!r} is closed")
        buf = seg.buf
        # The newest cell has the highest sequence; peek all (cheap: one 8-byte copy each).
        best_seq, best_off = 0, -1
        for i in range(self.cells):
            off = self._cells_at + i * self._stride
            raw = _SEQ.unpack_from(buf, off)[0]
            if raw & 1:
                continue  # being written: its predecessor is the newest complete frame
            if raw >> 1 > best_seq:
                best_seq, best_off = raw >> 1, off
        if best_off >= 0 and best_seq > self._last.seq:
            got = _read_cell(buf, best_off, 16 + self._nbytes, self.max_retries, self.stats, self.checksum)
            if got is not None:
                seq_bytes, body = got
                stamp = _STAMP.unpack_from(body, 8)[0]
                data = np.frombuffer(body, dtype=self.dtype, count=self._nbytes // self.dtype.itemsize, offset=16).reshape(self.shape)
                self._last = Frame(_SEQ.unpack(seq_bytes)[0] >> 1, stamp, 0.0, data)
                self.stats.reads += 1
        last = self._last
        return Frame(last.seq, last.stamp_s, self._clock.now() - last.stamp_s, last.data)

    def read_new(self, after_seq: int) -> Frame | None:
        """The newest frame if its sequence is above ``after_seq``, else None (nothing new)."""
        f = self.latest()
        return f if f.seq > after_seq else None

    def close(self) -> None:
        seg, self._seg = self._seg, None
        if seg is not None:
            seg.close()

    def __enter__(self) -> "FrameRingReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
