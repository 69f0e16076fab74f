"""The reader's default caps at their exact boundaries, judged from the tar headers alone (found by mutation
testing: the tests passed their own limits, so the defaults and the ``>`` of each cap went unchecked).

A header can claim any size without the data being there: the reader checks the claim before it reads, so
a claim one byte over a cap is refused as over the limit, and a claim exactly at the cap passes the check
and fails later, as a truncated archive. Messages are matched on their own words only."""

from __future__ import annotations

import tarfile

import pytest

from edge.bundle import read_bundle
from edge.bundle.manifest import (
    DEFAULT_MEMBER_LIMIT_BYTES,
    MANIFEST_DEPTH_LIMIT,
    MANIFEST_LIMIT_BYTES,
    MEMBER_COUNT_LIMIT,
    SIGNATURE_LIMIT_BYTES,
    json_depth_exceeds,
)
from edge.errors import BundleError
from tests.runtime.hostile import regular_member, tar_bytes, with_manifest


def _header_only(tmp_path, name: str, claimed_size: int):
    """A tar whose one member's header claims ``claimed_size`` bytes that the file does not hold."""
    info = tarfile.TarInfo(name)
    info.size = claimed_size
    info.mode = 0o644
    path = tmp_path / f"{name}-{claimed_size}.edgebundle"
    path.write_bytes(info.tobuf(tarfile.GNU_FORMAT))
    return path


@pytest.mark.parametrize("name, cap", [("model.onnx", DEFAULT_MEMBER_LIMIT_BYTES),
                                       ("manifest.json", MANIFEST_LIMIT_BYTES),
                                       ("manifest.sig", SIGNATURE_LIMIT_BYTES)])
def test_each_members_cap_is_enforced_from_its_header_at_the_exact_byte(tmp_path, name, cap):
    with pytest.raises(BundleError, match="over the .*-byte limit"):
        read_bundle(_header_only(tmp_path, name, cap + 1))
    with pytest.raises(BundleError, match="corrupt or truncated"):  # at the cap: passes, then the data is missing
        read_bundle(_header_only(tmp_path, name, cap))


def test_the_default_caps_are_the_documented_ones():
    """The caps pinned as figures (256 MiB a file, 4 MiB a manifest, 64 KiB a signature, 256 members, 64
    levels): the other tests take the caps from edge.bundle.manifest, so they cannot see a changed figure.
    A bundle near a cap read by devices running an older reader is refused by some and not others: a change
    here is a format change, made on purpose, with this test."""
    assert (DEFAULT_MEMBER_LIMIT_BYTES, MANIFEST_LIMIT_BYTES, SIGNATURE_LIMIT_BYTES) == (2**28, 2**22, 2**16)
    assert (MEMBER_COUNT_LIMIT, MANIFEST_DEPTH_LIMIT) == (256, 64)


def test_exactly_the_member_count_limit_passes_the_header_scan(tmp_path):
    parts = [regular_member(f"f{i}.bin", b"") for i in range(MEMBER_COUNT_LIMIT)]
    path = tmp_path / "full.edgebundle"
    path.write_bytes(tar_bytes(*parts))
    with pytest.raises(BundleError, match="has no manifest.json"):  # the count passed; the next check speaks
        read_bundle(path)


def test_json_nesting_exactly_at_the_limit_passes_and_one_deeper_is_refused(tmp_path):
    deep = "[" * MANIFEST_DEPTH_LIMIT + "]" * MANIFEST_DEPTH_LIMIT
    assert not json_depth_exceeds(deep.encode(), MANIFEST_DEPTH_LIMIT)
    assert json_depth_exceeds(("[" + deep + "]").encode(), MANIFEST_DEPTH_LIMIT)
    assert not json_depth_exceeds(b'{"a": "[[[[[[[[[[", "b": "\\"[[["}', 1)  # brackets in strings do not count
    assert not json_depth_exceeds(b"", 0)
    at_limit = '{"parity": ' + "[" * (MANIFEST_DEPTH_LIMIT - 1) + "]" * (MANIFEST_DEPTH_LIMIT - 1) + "}"
    with pytest.raises(BundleError) as info:
        read_bundle(with_manifest(tmp_path / "at.edgebundle", at_limit))
    assert "nested deeper" not in str(info.value)  # refused by the schema (no name, ...), not by the depth
    with pytest.raises(BundleError, match="nested deeper than"):
        read_bundle(with_manifest(tmp_path / "over.edgebundle", '{"parity": ' + deep + "}"))


def test_a_pax_sparse_member_is_refused_as_sparse_from_its_header(tmp_path):
    """A PAX (GNU 0.1) sparse member is a regular file by its type; only ``issparse`` tells it expands."""
    info = tarfile.TarInfo("part.bin")
    info.size = 512
    info.pax_headers = {"GNU.sparse.map": "0,512", "GNU.sparse.size": str(100_000_000), "GNU.sparse.name": "part.bin"}
    path = tmp_path / "pax-sparse.edgebundle"
    path.write_bytes(info.tobuf(tarfile.PAX_FORMAT) + b"\x01" * 512 + b"\0" * 1024)
    with pytest.raises(BundleError, match="is a sparse file"):
        read_bundle(path)
