"""The handoff's shared-memory segments: layout, create/attach/unlink, naming and stale-segment reclaim.

A segment is a 64-byte header, the writer's JSON description (slot fields or frame shape), then
``n_cells`` cells at 64-byte-aligned offsets, each ``[seq u64][crc u32][pad u32][stamp f64][payload]``
(:mod:`edge.control.handoff.slot` says how the cells are written and read).

Lifecycle: the writer owns the segment (``create``); Python's resource tracker unlinks it if the writer
process dies without unlinking, and :func:`sweep_stale_segments` removes edge segments whose writer pid
is dead (for the case where the tracker died too). Readers attach *untracked*, so a reader exiting never
destroys the writer's segment. A writer dying mid-write leaves ``seq`` odd: readers keep returning their
last good sample, its age growing. Names are random by default; a fixed name held by a dead writer is
reclaimed, one held by a live writer is refused.

Trust: a reader checks everything the header claims before it relies on it (:func:`read_header`):
magic, version, kind, that the description is a UTF-8 JSON object inside the segment, that the cells
fit their stride and end inside the segment; the slot and ring modules check their own description
(fields, shape, dtype) against the payload size. Anything else raises :class:`InitialisationError`
saying what is wrong. Segments are 0600: a reader running as another user gets
:class:`~edge.errors.AccessDeniedError` (a ``PermissionError``) naming the owner.

Truncation: a segment cut short while mapped (``ftruncate`` by some other process of the same user;
edge itself never shrinks one) makes any access past the new end a SIGBUS, which kills the process:
Python cannot catch it. So the segment's file size is checked against the layout on attach and before
every read and write (:meth:`Segment.file_size`, one ``lseek``), which turns a truncated segment into
an :class:`~edge.errors.OperationError`. Measured (timeit, 2-core development VM, 3 fields): the
``lseek`` costs about 0.8 µs (``fstat``: 2.7 µs), so a slot read of an unchanged value goes from 0.5 to
1.3 µs and a slot write from 1.2 to 2.1 µs; next to a frame copy it is noise. It is on by default
because a control process killed by SIGBUS cannot run its failsafe; ``check_size=False`` on the slot's
writer and reader drops it where every microsecond counts (the ring always checks). A truncation
landing between the check and the copy (a window of a microsecond) still raises SIGBUS: the check
catches a segment that *is* truncated, not the race.

Everything here is shared by the slot and the frame ring modules; the package exports only
:data:`NAME_PREFIX` and :func:`sweep_stale_segments`.
"""

from __future__ import annotations

import errno
import json
import os
import re
import secrets
import stat
import struct
import sys
from typing import NamedTuple

from edge.errors import AccessDeniedError, EdgeValueError, InitialisationError, OperationError

NAME_PREFIX = "edge_"
KIND_SLOT = 1
KIND_RING = 2
FLAG_CRC = 1  # cells carry a CRC-32 that readers check
CELL_HEAD = 24  # seq u64, crc u32, pad u32, stamp f64
SEQ = struct.Struct("<Q")  # a cell's sequence word (and the header's writer pid)
CRC = struct.Struct("<I")
STAMP = struct.Struct("<d")

_MAGIC = b"EDGESHM1"
_VERSION = 2  # 2: the flags word (checksummed or not)
# magic, version, kind, writer_pid, payload_bytes, n_cells, meta_len, cell_stride, incarnation token, flags
_HEADER = struct.Struct("<8sIIQIIIIQI")
_HEADER_BYTES = 64
_WRITER_PID_AT = 16
_META_MAX = 4096 - _HEADER_BYTES
_NAME_RE = re.compile(r"^[A-Za-z0-9_.\-]{1,120}$")
KIND_NAMES = {KIND_SLOT: "value slot", KIND_RING: "frame ring"}


def align64(n: int) -> int:
    return (n + 63) // 64 * 64


def _meta_bytes(meta: dict) -> bytes:
    return json.dumps(meta, separators=(",", ":")).encode("utf-8")


def cells_offset(meta: dict) -> int:
    """Where the first cell starts in a segment described by ``meta`` (after header and description)."""
    return align64(_HEADER_BYTES + len(_meta_bytes(meta)))


class Segment:
    """A mapped shared-memory segment. ``owner`` segments were created here and are unlinked by us."""

    def __init__(self) -> None:
        self.name: str = ""
        self.buf: memoryview | None = None
        self.owner = False
        self._shm = None  # multiprocessing.shared_memory.SharedMemory (created or attached on >= 3.13)
        self._mmap = None  # mmap.mmap for an untracked attach on < 3.13
        self._fd = -1  # the shm descriptor of an untracked attach, kept open to check the file's size

    @property
    def fd(self) -> int:
        """The segment's descriptor (for :meth:`file_size`); -1 once closed."""
        if self._shm is not None:
            return self._shm._fd
        return self._fd

    def file_size(self) -> int:
        """The segment file's size now, in bytes: one ``lseek`` (about 1 µs; see the module docstring)."""
        return os.lseek(self.fd, 0, os.SEEK_END)

    def truncated(self, needed: int) -> OperationError:
        """The error for a segment cut below the ``needed`` bytes its layout occupies."""
        try:
            now = f"{self.file_size()} bytes"
        except OSError:
            now = "unknown size"
        return OperationError(
            f"shared memory {self.name!r} was truncated to {now} while mapped; its layout needs {needed} bytes. "
            "Some other process cut it short (edge never shrinks a segment): stop it, then restart the writer "
            "and reconnect")

    @classmethod
    def create(cls, name: str, size: int) -> "Segment":
        from multiprocessing import shared_memory

        seg = cls()
        # Tracked by the resource tracker on purpose: if this process dies, the tracker unlinks it.
        seg._shm = shared_memory.SharedMemory(name=name, create=True, size=size)
        seg.name = name
        seg.buf = seg._shm.buf
        seg.owner = True
        return seg

    @classmethod
    def attach(cls, name: str) -> "Segment":
        seg = cls()
        seg.name = name
        try:
            if sys.version_info >= (3, 13):
                from multiprocessing import shared_memory

                seg._shm = shared_memory.SharedMemory(name=name, track=False)
                seg.buf = seg._shm.buf
            else:
                seg._map_untracked(name)
        except PermissionError as exc:
            seg.close()
            raise _access_denied(name) from exc
        except BaseException:
            seg.close()
            raise
        return seg

    def _map_untracked(self, name: str) -> None:
        # Before 3.13 SharedMemory(name) registers the segment with this process's resource
        # tracker, which then unlinks the *writer's* segment when this reader exits (and
        # unregistering afterwards corrupts a tracker shared with the writer). Map it directly.
        import _posixshmem  # CPython's own shm_open binding, used by multiprocessing.shared_memory
        import mmap

        self._fd = _posixshmem.shm_open("/" + name, os.O_RDWR, mode=0o600)
        size = os.fstat(self._fd).st_size
        if size <= 0:
            raise FileNotFoundError(f"shared memory segment {name!r} is empty (being created?)")
        self._mmap = mmap.mmap(self._fd, size)  # the descriptor stays open: file_size() checks it
        self.buf = memoryview(self._mmap)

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
            SEQ.pack_into(self.buf, _WRITER_PID_AT, 0)  # no live writer: a successor may take the name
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


def _access_denied(name: str) -> AccessDeniedError:
    """The error for a segment this user may not open, naming its owner (from ``/dev/shm``, where there is one)."""
    try:
        info = os.stat(f"/dev/shm/{name}")
        try:
            import pwd

            user = repr(pwd.getpwuid(info.st_uid).pw_name)
        except (ImportError, KeyError):
            user = "an unnamed user"
        owner = f"{user} (uid {info.st_uid}, mode {stat.S_IMODE(info.st_mode):04o})"
    except OSError:
        owner = "another user"
    return AccessDeniedError(
        errno.EACCES,
        f"shared memory {name!r} belongs to {owner} and this process (uid {os.geteuid()}) may not open it. "
        "Edge segments are private to their writer's user (mode 0600): run the reader as the same user as the "
        "writer")


def pid_alive(pid: int) -> bool:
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


def check_name(name: str) -> str:
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise EdgeValueError(
            f"shared-memory name must be 1-120 characters of [A-Za-z0-9_.-], got {name!r}; "
            "pass name=None for a collision-free random name"
        )
    return name


def _new_name(label: str) -> str:
    label = re.sub(r"[^A-Za-z0-9]", "", label)[:24] or "slot"
    return f"{NAME_PREFIX}{label}_{os.getpid()}_{secrets.token_hex(4)}"


class Header(NamedTuple):
    """A segment's header as checked by :func:`read_header`; ``size`` is the bytes its layout occupies."""

    kind: int
    writer_pid: int
    payload: int  # bytes of one cell's payload
    n_cells: int
    stride: int  # bytes from one cell to the next
    meta: dict  # the writer's description (slot fields, or frame shape and dtype)
    token: int  # tells a re-created segment of the same name from the old one
    flags: int
    cells_at: int  # offset of the first cell
    size: int  # cells_at + n_cells * stride


def layout_error(name: str, what: str) -> InitialisationError:
    """The error for a segment whose header or description does not hold together."""
    return InitialisationError(
        f"shared memory {name!r} is not a usable edge handoff segment: {what}. It is damaged, truncated or "
        "written by something else: check the name the writer printed, or restart the writer")


def read_header(buf: memoryview, name: str) -> Header:
    """The header of the segment mapped at ``buf``, every claim checked against the mapping's size: the
    project's :class:`InitialisationError` saying what is wrong, never a parse or index error."""
    if len(buf) < _HEADER_BYTES:
        raise InitialisationError(
            f"shared memory {name!r} is {len(buf)} bytes, too small for an edge handoff segment "
            f"(its header alone is {_HEADER_BYTES}); check the name the writer printed")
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
    if kind not in KIND_NAMES:
        raise layout_error(name, f"unknown kind {kind} (expected {KIND_SLOT} for a slot, {KIND_RING} for a ring)")
    meta = _read_meta(buf, name, meta_len)
    if n_cells < 1:
        raise layout_error(name, "its header counts no cell")
    if stride % 64 or stride < CELL_HEAD + payload:
        raise layout_error(name, f"cell stride {stride} bytes: expected a multiple of 64 holding a "
                                 f"{CELL_HEAD}-byte cell head and the {payload}-byte payload")
    cells_at = align64(_HEADER_BYTES + meta_len)
    size = cells_at + n_cells * stride
    if size > len(buf):
        raise layout_error(name, f"its {n_cells} cell(s) of {stride} bytes end at byte {size}, past the end of "
                                 f"the segment ({len(buf)} bytes)")
    return Header(kind, pid, payload, n_cells, stride, meta, token, flags, cells_at, size)


def _read_meta(buf: memoryview, name: str, meta_len: int) -> dict:
    if meta_len > _META_MAX:
        raise layout_error(name, f"its description is {meta_len} bytes, at most {_META_MAX}")
    if _HEADER_BYTES + meta_len > len(buf):
        raise layout_error(name, f"its {meta_len}-byte description runs past the end of the segment "
                                 f"({len(buf)} bytes)")
    raw = bytes(buf[_HEADER_BYTES:_HEADER_BYTES + meta_len])
    try:
        meta = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise layout_error(name, f"its description is not UTF-8 JSON ({type(exc).__name__}: {exc}; "
                                 f"starts {raw[:40]!r})") from None
    if not isinstance(meta, dict):
        raise layout_error(name, f"its description is not a JSON object but {type(meta).__name__}")
    return meta


def attach_segment(name: str, kind: int, missing: str | None) -> tuple[Segment, Header]:
    """Attach ``name`` as a segment of ``kind`` (its header checked, its file size at least its layout's).
    ``missing``: the error message when no segment has that name (None: the FileNotFoundError itself)."""
    try:
        seg = Segment.attach(name)
    except FileNotFoundError:
        if missing is None:
            raise
        raise InitialisationError(missing) from None
    try:
        header = read_header(seg.buf, name)
        if header.kind != kind:
            other = "SlotReader" if header.kind == KIND_SLOT else "FrameRingReader"
            raise InitialisationError(f"shared memory {name!r} is a {KIND_NAMES[header.kind]}, not a "
                                      f"{KIND_NAMES[kind]}; use {other}")
        if seg.file_size() < header.size:
            raise seg.truncated(header.size)
    except BaseException:
        seg.close()
        raise
    return seg, header


def create_segment(name: str | None, label: str, kind: int, payload: int, n_cells: int, meta: dict,
                   flags: int) -> Segment:
    """A new segment of ``n_cells`` cells of ``payload`` bytes, header written, owned by this process.
    ``name=None`` draws a random name from ``label``; a fixed name held by a dead writer is reclaimed."""
    meta_bytes = _meta_bytes(meta)
    if len(meta_bytes) > _META_MAX:
        raise EdgeValueError(
            f"slot description is {len(meta_bytes)} bytes, at most {_META_MAX}; use fewer/shorter fields")
    stride = align64(CELL_HEAD + payload)
    size = cells_offset(meta) + stride * n_cells
    seg = _create_named(name, label, size)
    buf = seg.buf
    buf[_HEADER_BYTES:_HEADER_BYTES + len(meta_bytes)] = meta_bytes
    # Magic last: a reader attaching during creation sees "not an edge segment yet", never a half header.
    token = secrets.randbits(64)  # tells a re-created segment of the same name from the old one
    _HEADER.pack_into(buf, 0, b"\0" * 8, _VERSION, kind, os.getpid(), payload, n_cells, len(meta_bytes), stride,
                      token, flags)
    buf[0:8] = _MAGIC
    return seg


def _create_named(name: str | None, label: str, size: int) -> Segment:
    explicit = name is not None
    for _attempt in range(3):
        seg_name = check_name(name) if explicit else _new_name(label)
        try:
            return Segment.create(seg_name, size)
        except FileExistsError:
            if not explicit:
                continue  # random-name collision: draw another
            _reclaim_or_refuse(seg_name)
    raise InitialisationError(
        f"could not create shared memory {name!r} after 3 attempts; another writer keeps creating it")


def _reclaim_or_refuse(name: str) -> None:
    try:
        seg = Segment.attach(name)
    except FileNotFoundError:
        return  # vanished meanwhile: just retry
    try:
        try:
            pid = read_header(seg.buf, name).writer_pid
        except InitialisationError as exc:
            raise InitialisationError(
                f"cannot create shared memory {name!r}: a segment of that name exists and {exc}. "
                "Choose another name, or remove /dev/shm/" + name + " if you know it is stale"
            ) from None
        if pid_alive(pid):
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
            seg = Segment.attach(entry)
        except (OSError, ValueError):
            continue
        try:
            pid = read_header(seg.buf, entry).writer_pid
        except (InitialisationError, ValueError):
            continue
        finally:
            seg.close()
        if not pid_alive(pid):
            _shm_unlink(entry)
            removed.append(entry)
    return removed
