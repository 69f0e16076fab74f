"""The frame ring: the slot's seqlock protocol over a ring of fixed-shape frames (camera → inference).

:class:`FrameRingWriter` writes each frame into the next of ``cells`` cells; :class:`FrameRingReader`
returns the newest consistent one, never blocking. Cells are written and read as in
:mod:`edge.control.handoff.slot` (whose docstring holds the memory-ordering argument), in a segment
of :mod:`edge.control.handoff.segment`.
"""

from __future__ import annotations

import math
import re
import zlib
from typing import Sequence

import numpy as np

from edge.clock import Clock, MonotonicClock
from edge.control.handoff.segment import (
    CELL_HEAD,
    CRC,
    FLAG_CRC,
    KIND_RING,
    SEQ,
    STAMP,
    Header,
    Segment,
    align64,
    attach_segment,
    cells_offset,
    check_name,
    create_segment,
    layout_error,
)
from edge.control.handoff.slot import ReaderStats, checksum_wanted, read_cell
from edge.errors import EdgeValueError, OperationError
from edge.lifecycle import Closing

__all__ = ["Frame", "FrameRingWriter", "FrameRingReader"]

# numpy's dtype.str of a plain number (what a writer records): bool, signed, unsigned, float, complex
_DTYPE_RE = re.compile(r"^[<>|=]?[biufc][0-9]{1,2}$")


def _frame_layout(header: Header, name: str) -> tuple[tuple[int, ...], np.dtype]:
    """The frame shape and dtype a ring's description records, checked against its payload size."""
    shape, dtype = header.meta.get("shape"), header.meta.get("dtype")
    if (not isinstance(shape, list) or not shape or len(shape) > 32
            or not all(type(d) is int and d > 0 for d in shape)):
        raise layout_error(name, f"its description's 'shape' must be a list of positive ints, got {shape!r:.80}")
    if not isinstance(dtype, str) or not _DTYPE_RE.match(dtype):
        raise layout_error(name, f"its description's 'dtype' must name a number type like '<f4' or '|u1', "
                                 f"got {dtype!r:.80}")
    dt = np.dtype(dtype)
    if math.prod(shape) * dt.itemsize != header.payload:
        raise layout_error(name, f"its frames of shape {shape} {dt} need {math.prod(shape) * dt.itemsize} bytes, "
                                 f"its payload is {header.payload}")
    if header.n_cells < 2:
        raise layout_error(name, f"a frame ring has at least 2 cells, its header counts {header.n_cells}")
    return tuple(shape), dt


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


class FrameRingWriter(Closing):
    """Single writer of a ring of ``cells`` frames of one ``shape``/``dtype`` (camera → inference).

    Each write goes to the next cell, so a reader copying the newest frame is not overwritten by the
    very next write (only by the one ``cells - 1`` later): with 3 cells a reader at least as fast as
    one frame period never retries. Frames are copied once into shared memory and once out.

    Example::

        ring = FrameRingWriter((64, 64, 3), np.uint8)
        ring.write(frame, stamp_s=capture_time_s)
    """

    def __init__(self, shape: Sequence[int], dtype=np.uint8, cells: int = 3, name: str | None = None, *,
                 clock: Clock | None = None, label: str = "frames",
                 checksum: bool | None = None):
        self._seg: Segment | None = None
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
        self.checksum = checksum_wanted(checksum)  # as for SlotWriter
        flags = FLAG_CRC if self.checksum else 0
        self._seg = create_segment(name, label, KIND_RING, self._nbytes, self.cells, meta, flags)
        self.name = self._seg.name
        self._cells_at = cells_offset(meta)
        self._stride = align64(CELL_HEAD + self._nbytes)
        self._need = self._cells_at + self.cells * self._stride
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
        if self._seg.file_size() < self._need:  # a truncated segment: writing would be a SIGBUS
            raise self._seg.truncated(self._need)
        buf = self._seg.buf
        seq_bytes = SEQ.pack(2 * seq)
        stamp_bytes = STAMP.pack(stamp)
        payload = memoryview(arr).cast("B")
        buf[off:off + 8] = SEQ.pack(2 * seq - 1)  # a slice store, never pack_into (module docstring)
        buf[off + 16:off + 24] = stamp_bytes
        buf[off + 24:off + 24 + self._nbytes] = payload
        if self.checksum:
            CRC.pack_into(buf, off + 8, zlib.crc32(payload, zlib.crc32(stamp_bytes, zlib.crc32(seq_bytes))))
        buf[off:off + 8] = seq_bytes
        self._seq = seq
        return seq

    def close(self, unlink: bool = True) -> None:
        """Unmap and (by default) unlink the ring (see :meth:`SlotWriter.close`). Safe to call twice."""
        seg, self._seg = self._seg, None
        if seg is not None:
            seg.release(unlink)

    def __del__(self) -> None:
        if getattr(self, "_seg", None) is not None:
            self.close()


class FrameRingReader(Closing):
    """Reader of a :class:`FrameRingWriter` ring: :meth:`latest` returns the newest consistent frame,
    never blocking; :meth:`read_new` returns it only if it is newer than the last one returned."""

    def __init__(self, name: str, *, clock: Clock | None = None, max_retries: int = 8):
        self._seg: Segment | None = None
        self.name = check_name(name)
        self._clock = clock if clock is not None else MonotonicClock()
        self.max_retries = int(max_retries)
        self.stats = ReaderStats()
        seg, header = attach_segment(self.name, KIND_RING, f"no frame ring named {name!r}; start the camera "
                                                           "process first")
        try:
            self.shape, self.dtype = _frame_layout(header, name)
        except BaseException:
            seg.close()
            raise
        self._seg = seg
        self.writer_pid = header.writer_pid
        self.checksum = bool(header.flags & FLAG_CRC)
        self.cells = header.n_cells
        self._nbytes = header.payload
        self._stride = header.stride
        self._cells_at = header.cells_at
        self._need = header.size
        self._last = Frame(0, -math.inf, math.inf, None)

    def latest(self) -> Frame:
        """The newest consistent frame (or the previous one if every attempt overlapped a write)."""
        seg = self._seg
        if seg is None or seg.buf is None:
            raise OperationError(f"frame ring reader {self.name!r} is closed")
        if seg.file_size() < self._need:  # a truncated segment: reading would be a SIGBUS
            raise seg.truncated(self._need)
        buf = seg.buf
        # The newest cell has the highest sequence; peek all (cheap: one 8-byte copy each).
        best_seq, best_off = 0, -1
        for i in range(self.cells):
            off = self._cells_at + i * self._stride
            raw = SEQ.unpack_from(buf, off)[0]
            if raw & 1:
                continue  # being written: its predecessor is the newest complete frame
            if raw >> 1 > best_seq:
                best_seq, best_off = raw >> 1, off
        if best_off >= 0 and best_seq > self._last.seq:
            body = slice(best_off + 8, best_off + CELL_HEAD + self._nbytes)
            got = read_cell(buf, best_off, body, self.max_retries, self.stats, self.checksum,
                            SEQ.unpack_from(buf, best_off)[0])
            if got is not None:
                raw, cell = got
                stamp = STAMP.unpack_from(cell, 8)[0]
                data = np.frombuffer(cell, dtype=self.dtype, count=self._nbytes // self.dtype.itemsize,
                                     offset=16).reshape(self.shape)
                self._last = Frame(raw >> 1, stamp, 0.0, data)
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

