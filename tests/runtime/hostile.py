"""Hostile bundles for the bundle reader's tests: a real shipped bundle taken apart, edited and put back
together, GNU sparse members (tarfile cannot write them, so their headers are built here by hand)."""

from __future__ import annotations

import json
import tarfile
from pathlib import Path
from typing import Any

REAL_BUNDLE = Path(__file__).resolve().parents[2] / "models" / "brake_pressure.edgebundle"  # the smallest shipped
BLOCK = tarfile.BLOCKSIZE


def real_members(path: Path = REAL_BUNDLE) -> list[tuple[str, bytes]]:
    """The (name, bytes) of every member of a bundle, in archive order."""
    with tarfile.open(path) as tar:
        return [(m.name, tar.extractfile(m).read()) for m in tar]


def real_manifest() -> dict[str, Any]:
    return json.loads(dict(real_members())["manifest.json"])


def _padded(data: bytes) -> bytes:
    return data + b"\0" * (-len(data) % BLOCK)


def regular_member(name: str, data: bytes) -> bytes:
    """A GNU-format header for a regular file and its padded data."""
    info = tarfile.TarInfo(name)
    info.size = len(data)
    info.mode = 0o644
    return info.tobuf(tarfile.GNU_FORMAT) + _padded(data)


def sparse_member(name: str, stored: bytes, real_size: int) -> bytes:
    """A GNU sparse member (type 'S'): ``stored`` at offset 0, then a hole up to ``real_size`` bytes, which
    tarfile fills with zeros when the member is read."""
    info = tarfile.TarInfo(name)
    info.type = tarfile.GNUTYPE_SPARSE
    info.size = len(stored)
    header = bytearray(info.tobuf(tarfile.GNU_FORMAT))
    header[386:398] = tarfile.itn(0, 12, tarfile.GNU_FORMAT)  # sparse map entry 0: offset,
    header[398:410] = tarfile.itn(len(stored), 12, tarfile.GNU_FORMAT)  # length
    header[483:495] = tarfile.itn(real_size, 12, tarfile.GNU_FORMAT)  # the size it expands to
    header[148:156] = b" " * 8  # the checksum is computed with its own field as spaces
    header[148:156] = b"%06o\0 " % sum(header)
    return bytes(header) + _padded(stored)


def tar_bytes(*members: bytes) -> bytes:
    """Concatenated member blocks and the end-of-archive marker."""
    return b"".join(members) + b"\0" * (2 * BLOCK)


def sparse_bomb(path: Path, members: int = 12, real_size: int = 250_000_000, stored_bytes: int = 10_000) -> Path:
    """The adversarial review's bundle: the real manifest (unsigned) and ``members`` GNU sparse members of
    ``real_size`` bytes each (12 x 250 MB = 3 GB once read) in a file of about 150 KB."""
    manifest = dict(real_members())["manifest.json"]
    parts = [regular_member("manifest.json", manifest)]
    parts += [sparse_member(f"part{i:02d}.bin", b"\x01" * stored_bytes, real_size) for i in range(members)]
    path.write_bytes(tar_bytes(*parts))
    return path


def rebuilt(path: Path, members: list[tuple[str, bytes]]) -> Path:
    """Write ``members`` (name, bytes) as a plain tar (headers valid, content whatever it is)."""
    path.write_bytes(tar_bytes(*(regular_member(n, d) for n, d in members)))
    return path


def with_manifest(path: Path, manifest_text: str | bytes) -> Path:
    """The real bundle with its manifest.json replaced by ``manifest_text`` (no signature)."""
    text = manifest_text.encode() if isinstance(manifest_text, str) else manifest_text
    members = [(n, text if n == "manifest.json" else d) for n, d in real_members()]
    return rebuilt(path, members)
