"""Stays fixed (issue 13): property-based tests of the bundle reader and the manifest validator.

The property: whatever the input, only the project's error classes come out (never a traceback of
another class), never a hang, and memory stays bounded by the input's size. Inputs are a real shipped
bundle (models/brake_pressure.edgebundle, signed here with a fresh key or not) taken apart and mutated:
members dropped, duplicated, reordered, renamed, retyped, made sparse, their data edited; header fields
rewritten (checksum fixed, so tarfile believes them); raw bytes flipped, inserted, cut. The validator gets
the real manifest with any field replaced or removed, and arbitrary JSON.

Fast by default (``EDGE_HYPOTHESIS_EXAMPLES``, 50 cases per property); a deep run sets it higher, e.g.
``EDGE_HYPOTHESIS_EXAMPLES=5000 pytest tests/runtime/test_bundle_properties.py``.
"""

from __future__ import annotations

import copy
import json
import os
import signal
import tarfile
import tracemalloc
from contextlib import contextmanager

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from edge.bundle import Manifest, public_key_hex, read_bundle, write_bundle
from edge.errors import EdgeError
from edge.runtime.info_cmd import format_manifest
from tests.runtime.hostile import BLOCK, real_manifest, real_members, sparse_member

EXAMPLES = int(os.environ.get("EDGE_HYPOTHESIS_EXAMPLES", "50"))
PROPERTY = settings(max_examples=EXAMPLES, deadline=None, derandomize=EXAMPLES <= 50,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
HANG_S = 10.0  # one read of a ~100 KB bundle takes milliseconds
MEMORY_SLACK_BYTES = 4 * 1024 * 1024


class Hang(Exception):
    pass


@contextmanager
def bounded(input_bytes: int):
    """Fail on a hang (SIGALRM) or if Python allocations peak above 4x the input plus a slack."""
    def on_alarm(signum, frame):
        raise Hang(f"no answer within {HANG_S} s")

    previous = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, HANG_S)
    tracing = tracemalloc.is_tracing()
    if not tracing:
        tracemalloc.start()
    tracemalloc.reset_peak()
    try:
        yield
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        if not tracing:
            tracemalloc.stop()
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
    assert peak <= 4 * input_bytes + MEMORY_SLACK_BYTES, f"peak {peak} bytes for a {input_bytes}-byte input"


# --- the reader ---------------------------------------------------------------------------------------------

MEMBER_TYPES = [tarfile.REGTYPE, tarfile.AREGTYPE, tarfile.LNKTYPE, tarfile.SYMTYPE, tarfile.CHRTYPE,
                tarfile.BLKTYPE, tarfile.DIRTYPE, tarfile.FIFOTYPE, tarfile.CONTTYPE, tarfile.GNUTYPE_LONGNAME,
                tarfile.GNUTYPE_SPARSE, tarfile.XHDTYPE, tarfile.XGLTYPE, b"Z"]
HEADER_FIELDS = {"name": (0, 100), "mode": (100, 8), "size": (124, 12), "type": (156, 1), "linkname": (157, 100),
                 "magic": (257, 8), "prefix": (345, 155)}

index = st.integers(0, 20)
member_ops = st.one_of(
    st.tuples(st.just("drop"), index),
    st.tuples(st.just("dup"), index),
    st.tuples(st.just("swap"), index, index),
    st.tuples(st.just("rename"), index, st.text(min_size=0, max_size=120)),
    st.tuples(st.just("data"), index, st.binary(max_size=600)),
    st.tuples(st.just("edit"), index, st.integers(0, 30_000), st.binary(min_size=1, max_size=8)),
    st.tuples(st.just("add"), st.sampled_from(["extra.bin", "manifest.json", "manifest.sig", "probe.npz"]),
              st.binary(max_size=300)),
    st.tuples(st.just("sparse"), index, st.integers(0, 300_000_000)),
    st.tuples(st.just("type"), index, st.sampled_from(MEMBER_TYPES)),
)
byte_ops = st.one_of(
    st.tuples(st.just("header"), index, st.sampled_from(sorted(HEADER_FIELDS)), st.binary(max_size=24)),
    st.tuples(st.just("flip"), st.integers(0, 10**6), st.integers(1, 255)),
    st.tuples(st.just("insert"), st.integers(0, 10**6), st.binary(min_size=1, max_size=600)),
    st.tuples(st.just("cut"), st.integers(0, 10**6), st.integers(1, 2000)),
    st.tuples(st.just("truncate"), st.integers(0, 10**6)),
)


def _apply_member_op(members: list[list], op: tuple) -> None:
    kind = op[0]
    if kind == "add":
        members.append([op[1], op[2], tarfile.REGTYPE, None])
        return
    if not members:
        return
    i = op[1] % len(members)
    if kind == "drop":
        del members[i]
    elif kind == "dup":
        members.insert(i, list(members[i]))
    elif kind == "swap":
        j = op[2] % len(members)
        members[i], members[j] = members[j], members[i]
    elif kind == "rename":
        members[i][0] = op[2]
    elif kind == "data":
        members[i][1] = op[2]
    elif kind == "edit":
        data = members[i][1]
        pos = op[2] % (len(data) + 1)
        members[i][1] = data[:pos] + op[3] + data[pos + len(op[3]):]
    elif kind == "sparse":
        members[i][3] = op[2]
    elif kind == "type":
        members[i][2] = op[2]


def _member_bytes(name: str, data: bytes, type_: bytes, sparse_size: int | None) -> bytes:
    if sparse_size is not None:
        return sparse_member(name, data, sparse_size)
    info = tarfile.TarInfo(name)
    info.size = len(data)
    info.type = type_
    try:
        header = info.tobuf(tarfile.GNU_FORMAT, errors="surrogateescape")
    except (ValueError, UnicodeError):
        header = tarfile.TarInfo("x").tobuf(tarfile.GNU_FORMAT)
    return header + data + b"\0" * (-len(data) % BLOCK)


def _assemble(members: list[list]) -> tuple[bytearray, list[int]]:
    """The tar bytes and the offset of each member's (last) header block."""
    out, headers = bytearray(), []
    for name, data, type_, sparse_size in members:
        chunk = _member_bytes(name, data, type_, sparse_size)
        data_blocks = -(-len(data) // BLOCK) * BLOCK
        headers.append(len(out) + len(chunk) - data_blocks - BLOCK)
        out += chunk
    out += b"\0" * (2 * BLOCK)
    return out, headers


def _apply_byte_op(raw: bytearray, headers: list[int], op: tuple) -> bytearray:
    kind = op[0]
    if kind == "header" and headers:
        at = headers[op[1] % len(headers)]
        start, length = HEADER_FIELDS[op[2]]
        raw[at + start:at + start + length] = op[3][:length].ljust(length, b"\0")
        raw[at + 148:at + 156] = b" " * 8  # a valid checksum: tarfile must believe the field
        raw[at + 148:at + 156] = b"%06o\0 " % sum(raw[at:at + BLOCK])
    elif kind == "flip" and raw:
        raw[op[1] % len(raw)] ^= op[2]
    elif kind == "insert":
        pos = op[1] % (len(raw) + 1)
        raw[pos:pos] = op[2]
    elif kind == "cut" and raw:
        pos = op[1] % len(raw)
        del raw[pos:pos + op[2]]
    elif kind == "truncate":
        del raw[op[1] % (len(raw) + 1):]
    return raw


@pytest.fixture(scope="module")
def sources(tmp_path_factory):
    """The real bundle's members unsigned and signed with a fresh key, and that key."""
    from cryptography.hazmat.primitives.asymmetric import ed25519

    key = ed25519.Ed25519PrivateKey.generate()
    members = real_members()
    manifest = json.loads(dict(members)["manifest.json"])
    files = {n: d for n, d in members if n not in ("manifest.json", "manifest.sig")}
    signed = write_bundle(tmp_path_factory.mktemp("signed") / "s.edgebundle", manifest, files, signing_key=key)
    read_bundle(signed, trusted_keys=[public_key_hex(key)])  # imports done before memory is measured
    return {"unsigned": members, "signed": real_members(signed), "key": public_key_hex(key),
            "dir": tmp_path_factory.mktemp("fuzz")}


def _read(sources, raw: bytes, signed: bool) -> None:
    path = sources["dir"] / "fuzz.edgebundle"
    path.write_bytes(raw)
    with bounded(len(raw)):
        try:
            read_bundle(path, trusted_keys=[sources["key"]] if signed else None)
        except EdgeError:
            pass


@PROPERTY
@given(signed=st.booleans(), ops=st.lists(member_ops, max_size=4), raw_ops=st.lists(byte_ops, max_size=3))
def test_a_mutated_real_bundle_gives_only_edge_errors(sources, signed, ops, raw_ops):
    members = [[n, d, tarfile.REGTYPE, None] for n, d in sources["signed" if signed else "unsigned"]]
    for op in ops:
        _apply_member_op(members, op)
    raw, headers = _assemble(members)
    for op in raw_ops:
        raw = _apply_byte_op(raw, headers, op)
    _read(sources, bytes(raw), signed)


@PROPERTY
@given(signed=st.booleans(), flips=st.lists(st.tuples(st.integers(0, 10**6), st.integers(1, 255)), min_size=1,
                                            max_size=6))
def test_flipped_bytes_in_a_real_bundle_give_only_edge_errors(sources, signed, flips):
    raw, _ = _assemble([[n, d, tarfile.REGTYPE, None] for n, d in sources["signed" if signed else "unsigned"]])
    for pos, mask in flips:
        raw[pos % len(raw)] ^= mask
    _read(sources, bytes(raw), signed)


# --- the manifest validator ---------------------------------------------------------------------------------

json_scalars = st.one_of(st.none(), st.booleans(), st.integers(-(10**400), 10**400), st.integers(-3, 40),
                         st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=12),
                         st.sampled_from(["model", "onnx", "int8", "standard", "minmax", "features", "probe.npz",
                                          "model.onnx", "NC", "float32", "regression", "classification"]))
json_values = st.recursive(json_scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=5), st.dictionaries(st.text(max_size=8), inner, max_size=5)), max_leaves=25)
deep = st.integers(1, 800).map(lambda depth: json.loads("[" * depth + "]" * depth))  # json.loads stops at ~1000


def _paths(value, prefix=()):
    yield prefix
    children = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, list) else ()
    for key, child in children:
        yield from _paths(child, prefix + (key,))


REAL_MANIFEST = real_manifest()
PATHS = sorted(set(p for p in _paths(REAL_MANIFEST) if p), key=repr)


def _validate_and_show(data) -> None:
    with bounded(len(json.dumps(data, default=repr)) if _shallow(data) else 1_000_000):
        try:
            manifest = Manifest.from_dict(data)
        except EdgeError:
            return
        format_manifest(manifest, signed_by=None)  # what `edge info` prints must not crash either
        json.dumps(manifest.to_dict())


def _shallow(data) -> bool:
    try:
        json.dumps(data)
        return True
    except (RecursionError, ValueError, TypeError):
        return False


@PROPERTY
@given(edits=st.lists(st.tuples(st.sampled_from(PATHS), st.one_of(json_values, deep, st.just("<delete>"))),
                      min_size=1, max_size=4))
def test_the_real_manifest_with_fields_replaced_gives_only_bundle_errors(edits):
    data = copy.deepcopy(REAL_MANIFEST)
    for path, value in edits:
        parent = data
        try:
            for key in path[:-1]:
                parent = parent[key]
            if value == "<delete>":
                del parent[path[-1]]
            else:
                parent[path[-1]] = value
        except (KeyError, IndexError, TypeError):
            continue  # an earlier edit removed or replaced this path
    _validate_and_show(data)


@PROPERTY
@given(data=json_values)
def test_arbitrary_json_gives_only_bundle_errors(data):
    _validate_and_show(data)
