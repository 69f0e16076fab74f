"""The frame ring: the slot's seqlock protocol over a ring of fixed-shape frames (camera → inference).

:class:`FrameRingWriter` writes each frame into the next of ``cells`` cells; :class:`FrameRingReader`
returns the newest consistent one, never blocking. Cells are written and read as in
:mod:`edge.control.handoff.slot` (whose docstring holds the memory-ordering argument), in a segment
of :mod:`edge.control.handoff.segment`.
"""

from __future__ import annotations

import math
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
    Segment,
    align64,
    cells_offset,
    check_name,
    create_segment,
    read_header,
)
from edge.control.handoff.slot import ReaderStats, checksum_wanted, read_cell
from edge.errors import EdgeValueError, InitialisationError, OperationError

__all__ = ["Frame", "FrameRingWriter", "FrameRingReader"]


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
        self._seg: Segment | None = None
        self.name = check_name(name)
        self._clock = clock if clock is not None else MonotonicClock()
        self.max_retries = int(max_retries)
        self.stats = ReaderStats()
        try:
            seg = Segment.attach(self.name)
        except FileNotFoundError:
            raise InitialisationError(f"no frame ring named {name!r}; start the camera process first") from None
        try:
            kind, self.writer_pid, nbytes, n_cells, stride, meta, _token, flags = read_header(seg.buf, name)
            if kind != KIND_RING:
                raise InitialisationError(f"shared memory {name!r} is a value slot, not a frame ring; use SlotReader")
        except BaseException:
            seg.close()
            raise
        self._seg = seg
        self.checksum = bool(flags & FLAG_CRC)
        self.shape = tuple(meta["shape"])
        self.dtype = np.dtype(meta["dtype"])
        self.cells = n_cells
        self._nbytes = nbytes
        self._stride = stride
        self._cells_at = cells_offset(meta)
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

    def __enter__(self) -> "FrameRingReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
