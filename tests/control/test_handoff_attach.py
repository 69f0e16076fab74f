"""Attaching to a handoff segment that is not what its header says: truncated, partial, foreign, another
user's. Every case raises the project's error saying what is wrong (issue 13 item 9), and a property suite
(hypothesis) holds it: any bytes in a segment give a reader or an InitialisationError, nothing else.

A truncated segment can kill the process touching it with SIGBUS, so those cases run in a child process
where a SIGBUS shows up as a failed exit status instead of a dead pytest.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from multiprocessing import shared_memory
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from edge.control.handoff import FrameRingReader, FrameRingWriter, SlotReader, SlotWriter
from edge.control.handoff import segment as seg_mod
from edge.errors import EdgeError, InitialisationError
from tests.control import _handoff_procs as procs

ROOT = Path(__file__).resolve().parents[2]
PROCS = Path(procs.__file__).resolve()
EXAMPLES = int(os.environ.get("EDGE_HYPOTHESIS_EXAMPLES", "50"))


def _unique(label: str) -> str:
    return f"edge_test_{label}_{os.getpid()}_{time.monotonic_ns() % 10**9}"


def _image(kind: str) -> bytes:
    """The bytes of a real, written segment: a slot of two fields, or a ring of three 4x3 float32 frames."""
    if kind == "slot":
        with SlotWriter(("roll_rad", "rate_rad_s"), checksum=True) as w:
            w.write_values((0.5, -0.25))
            return bytes(w._seg.buf)
    with FrameRingWriter((4, 3), np.float32, cells=3, checksum=True) as w:
        w.write(np.arange(12, dtype=np.float32).reshape(4, 3))
        return bytes(w._seg.buf)


class _Planted:
    """A segment of exactly ``data`` under a fresh edge name, as a foreign or damaged writer left it."""

    def __init__(self, data: bytes):
        self.name = _unique("planted")
        self.shm = shared_memory.SharedMemory(name=self.name, create=True, size=max(len(data), 1))
        if len(data) < self.shm.size:  # SharedMemory never makes a 0-byte segment: cut it to size
            os.ftruncate(self.shm._fd, len(data))
        self.shm.buf[:len(data)] = data

    def __enter__(self) -> "_Planted":
        return self

    def __exit__(self, *exc) -> None:
        try:
            self.shm.close()
        except BufferError:
            pass
        self.shm.unlink()


def _header(data: bytes) -> list:
    return list(seg_mod._HEADER.unpack_from(data, 0))


def _with_header(data: bytes, **changes) -> bytes:
    fields = ("magic", "version", "kind", "pid", "payload", "n_cells", "meta_len", "stride", "token", "flags")
    values = dict(zip(fields, _header(data), strict=True))
    values.update(changes)
    out = bytearray(data)
    seg_mod._HEADER.pack_into(out, 0, *(values[f] for f in fields))
    return bytes(out)


def _with_meta(data: bytes, meta: bytes) -> bytes:
    """The segment with ``meta`` as its description (the header's meta_len following it), cells kept."""
    out = bytearray(_with_header(data, meta_len=len(meta)))
    out[64:64 + len(meta)] = meta
    return bytes(out)


def _reader_for(kind: str):
    return SlotReader if kind == "slot" else FrameRingReader


# -- a foreign or partial layout ---------------------------------------------------------------------

SLOT_DAMAGE = {
    # case: (how to damage a slot's bytes, words of the message that says what is wrong)
    "header only": (lambda d: d[:64], "past the end"),
    "meta_len past the end": (lambda d: _with_header(d, meta_len=5000), "description"),
    "meta not utf-8": (lambda d: _with_meta(d, b'{"fields": ["\xff\xfe"]}'), "description"),
    "meta not json": (lambda d: _with_meta(d, b'{"fields": [roll]}   '), "description"),
    "meta not an object": (lambda d: _with_meta(d, b'[1, 2, 3]'), "description"),
    "meta deeply nested": (lambda d: _with_meta(d, b"[" * 3000 + b"]" * 3000), "description"),
    "no fields": (lambda d: _with_meta(d, b'{"shape": [2]}'), "fields"),
    "fields not names": (lambda d: _with_meta(d, b'{"fields": [1, 2]}'), "fields"),
    "fields and payload disagree": (lambda d: _with_header(d, payload=24), "payload"),
    "cells past the end": (lambda d: _with_header(d, n_cells=50), "past the end"),
    "no cells": (lambda d: _with_header(d, n_cells=0), "cell"),
    "stride too small": (lambda d: _with_header(d, stride=8), "stride"),
    "unknown kind": (lambda d: _with_header(d, kind=7), "kind"),
    "truncated cells": (lambda d: d[:len(d) - 40], "past the end"),
}

RING_DAMAGE = {
    "dtype object": (lambda d: _with_meta(d, json.dumps({"shape": [4, 3], "dtype": "|O"}).encode()), "dtype"),
    "dtype garbage": (lambda d: _with_meta(d, json.dumps({"shape": [4, 3], "dtype": "f4,(2)x"}).encode()), "dtype"),
    "dtype not a string": (lambda d: _with_meta(d, json.dumps({"shape": [4, 3], "dtype": 4}).encode()), "dtype"),
    "shape and payload disagree": (lambda d: _with_meta(d, json.dumps({"shape": [4, 4], "dtype": "<f4"}).encode()),
                                   "payload"),
    "shape not positive ints": (lambda d: _with_meta(d, json.dumps({"shape": [4, -3], "dtype": "<f4"}).encode()),
                                "shape"),
    "shape missing": (lambda d: _with_meta(d, json.dumps({"dtype": "<f4"}).encode()), "shape"),
    "one cell": (lambda d: _with_header(d, n_cells=1), "cells"),
}


DAMAGE = {(kind, case): how for kind, table in (("slot", SLOT_DAMAGE), ("ring", RING_DAMAGE))
          for case, how in table.items()}


@pytest.mark.parametrize("kind,case", list(DAMAGE), ids=[f"{k}: {c}" for k, c in DAMAGE])
def test_a_damaged_layout_is_refused_saying_what_is_wrong(kind, case):
    damage, words = DAMAGE[kind, case]
    with _Planted(damage(_image(kind))) as seg:
        with pytest.raises(InitialisationError) as info:
            reader = _reader_for(kind)(seg.name)
            reader.read() if kind == "slot" else reader.latest()
    assert words in str(info.value), str(info.value)
    assert type(info.value.__cause__) not in (UnicodeDecodeError, json.JSONDecodeError, KeyError)


def test_the_undamaged_images_attach_and_read():
    """The baseline of the cases above: the same bytes, undamaged, give the values written."""
    with _Planted(_image("slot")) as seg, SlotReader(seg.name) as r:
        assert r.read().values == (0.5, -0.25)
    with _Planted(_image("ring")) as seg, FrameRingReader(seg.name) as r:
        assert r.latest().data.tolist() == np.arange(12, dtype=np.float32).reshape(4, 3).tolist()


# -- truncated while mapped: in a child process, where SIGBUS would show ----------------------------


def _child(*args: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), str(PROCS.parent)]))
    return subprocess.Popen([sys.executable, str(PROCS), *args], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)


def _finish(p: subprocess.Popen, stdin: str = "") -> str:
    out, err = p.communicate(stdin, timeout=60)
    assert p.returncode == 0, f"child died with {p.returncode} (SIGBUS is -{int(signal.SIGBUS)}): {err[-2000:]}"
    return out.strip().splitlines()[-1]


@pytest.mark.parametrize("kind", ["slot", "ring"])
@pytest.mark.parametrize("size", [0, 64, "one cell short"])
def test_a_segment_truncated_while_mapped_raises_instead_of_sigbus(kind, size):
    writer = SlotWriter(("a", "b")) if kind == "slot" else FrameRingWriter((64, 64, 3), np.uint8, cells=3)
    try:
        if kind == "slot":
            writer.write_values((1.0, 2.0))
        else:
            writer.write(np.ones((64, 64, 3), np.uint8))
        p = _child("attach-then-read", kind, writer.name)
        assert p.stdout.readline().strip() == "attached"
        full = len(writer._seg.buf)
        os.truncate(f"/dev/shm/{writer.name}", full - 64 if size == "one cell short" else size)
        last = _finish(p, "go\n")
        assert last.startswith("OperationError:") and "truncated" in last, last
    finally:
        writer.close()


@pytest.mark.parametrize("kind", ["slot", "ring"])
def test_a_writer_whose_segment_was_truncated_refuses_instead_of_sigbus(kind):
    last = _finish(_child("truncate-then-write", kind))
    assert last.startswith("OperationError:") and "truncated" in last, last


@pytest.mark.parametrize("kind", ["slot", "ring"])
def test_a_segment_truncated_before_attach_is_refused(kind):
    data = _image(kind)
    with _Planted(data[:len(data) - 64]) as seg:
        p = _child("attach-then-read", kind, seg.name)
        last = _finish(p, "go\n")
    assert last.startswith("InitialisationError:") and "past the end" in last, last


# -- another user's segment ---------------------------------------------------------------------------


def test_a_reader_under_another_uid_is_told_the_owner_and_the_fix():
    """Segments are 0600 (private to the writer's user). A reader of another user gets the project's
    PermissionError naming the owner. As root the reader is a forked child that drops to nobody."""
    with SlotWriter(("a",)) as w:
        w.write_values((1.0,))
        if os.geteuid() != 0:
            os.chmod(f"/dev/shm/{w.name}", 0)  # the same refusal for a non-root user
        read_fd, write_fd = os.pipe()
        pid = os.fork()
        if pid == 0:  # the child: report what attaching raised, then leave without running pytest's exit
            try:
                os.close(read_fd)
                if os.geteuid() == 0:
                    os.setgid(65534)
                    os.setuid(65534)
                try:
                    SlotReader(w.name)
                    report = {"raised": None}
                except BaseException as exc:  # noqa: BLE001 - the report carries whatever came
                    report = {"raised": [c.__name__ for c in type(exc).__mro__], "message": str(exc)}
                os.write(write_fd, json.dumps(report).encode())
            finally:
                os._exit(0)
        os.close(write_fd)
        with os.fdopen(read_fd) as f:
            report = json.loads(f.read() or "{}")
        os.waitpid(pid, 0)
    classes = report.get("raised") or []
    assert {"PermissionError", "OSError", "EdgeError"} <= set(classes), report
    message = report["message"]
    owner = os.getuid()
    assert f"uid {owner}" in message and "same user" in message, message


# -- stays fixed: any bytes give a reader or the project's error -------------------------------------


def _damaged(kind: str):
    base = _image(kind)
    header_fields = st.fixed_dictionaries({}, optional={
        "kind": st.integers(0, 2**32 - 1),
        "payload": st.one_of(st.integers(0, 2**32 - 1), st.integers(0, 200)),
        "n_cells": st.one_of(st.integers(0, 2**32 - 1), st.integers(0, 5)),
        "meta_len": st.one_of(st.integers(0, 2**32 - 1), st.integers(0, 300)),
        "stride": st.one_of(st.integers(0, 2**32 - 1), st.sampled_from([0, 8, 64, 128, 192])),
        "flags": st.integers(0, 2**32 - 1),
    })
    flips = st.lists(st.tuples(st.integers(0, len(base) - 1), st.integers(0, 255)), max_size=8)
    metas = st.one_of(st.none(), st.binary(max_size=200), st.recursive(
        st.none() | st.booleans() | st.integers(-2**70, 2**70) | st.floats() | st.text(max_size=8),
        lambda inner: st.lists(inner, max_size=4) | st.dictionaries(
            st.sampled_from(["fields", "shape", "dtype", "x"]), inner, max_size=4), max_leaves=12).map(
        lambda v: json.dumps(v).encode()))

    @st.composite
    def build(draw):
        data = base
        meta = draw(metas)
        if meta is not None:
            data = _with_meta(data, meta[:3000])
        data = _with_header(data, **draw(header_fields))
        out = bytearray(data)
        for at, value in draw(flips):
            if at >= 8:  # the magic stays: without it the first check already refuses everything
                out[at % len(out)] = value
        cut = draw(st.one_of(st.none(), st.integers(0, len(out))))
        return bytes(out if cut is None else out[:cut])

    return build()


@pytest.mark.parametrize("kind", ["slot", "ring"])
def test_any_segment_bytes_give_a_reader_or_the_projects_error(kind):
    @settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(data=_damaged(kind))
    def attach_and_read(data):
        with _Planted(data) as seg:
            for reader_class in (SlotReader, FrameRingReader):
                try:
                    with reader_class(seg.name) as r:
                        for _ in range(2):
                            r.read() if reader_class is SlotReader else r.latest()
                except EdgeError:
                    pass

    attach_and_read()
