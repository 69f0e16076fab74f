"""Reading a bundle: the tar's headers first, then the manifest and its signature, then the listed files
into memory (never extracted, never unpickled), each file's size and sha256 checked before anything uses it.

Nothing but headers is read until the headers pass (:func:`_check_member`): a regular, non-sparse file
with a flat, plain name, appearing once, under its size limit, at most :data:`MEMBER_COUNT_LIMIT` of
them, in a regular file no bigger than ``total_limit_bytes``. Then ``manifest.json`` and ``manifest.sig``
are read and checked; then every other member must be listed by the manifest with the size its header
gives, before its data is read. Sparse members are refused because they are the one way a tar's members
expand beyond the file (a 150 KB file can hold twelve 250 MB members); with them gone, the file's size
bounds what is read.
"""

from __future__ import annotations

import io
import json
import os
import tarfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping

from edge.bundle.files import open_regular
from edge.bundle.manifest import (
    DEFAULT_MEMBER_LIMIT_BYTES,
    DEFAULT_TOTAL_LIMIT_BYTES,
    MANIFEST_DEPTH_LIMIT,
    MANIFEST_LIMIT_BYTES,
    MANIFEST_NAME,
    MEMBER_COUNT_LIMIT,
    SAFE_NAME,
    SIGNATURE_LIMIT_BYTES,
    SIGNATURE_NAME,
    Manifest,
    json_depth_exceeds,
    sha256_hex,
)
from edge.bundle.schema import validate_manifest
from edge.bundle.signing import load_trusted_keys, verify_signature
from edge.errors import BundleError, IntegrityError, SignatureError


@dataclass(frozen=True)
class Bundle:
    """A bundle read into memory and verified: manifest, file contents, who signed it."""

    path: Path | None
    manifest: Manifest
    files: Mapping[str, bytes] = field(repr=False)
    signed_by: str | None = None

    def file(self, name: str) -> bytes:
        try:
            return self.files[name]
        except KeyError:
            raise BundleError(f"{self.path}: bundle has no file {name!r}; it has {sorted(self.files)}") from None

    def probe(self) -> dict[str, Any] | None:
        """The probe arrays (``inputs/<name>``, ``outputs/<artifact>/<name>``...) or None. Never unpickles."""
        name = self.manifest.probe_file
        if name is None:
            return None
        import zipfile

        import numpy as np

        try:
            with np.load(io.BytesIO(self.file(name)), allow_pickle=False) as npz:
                return {k: npz[k] for k in npz.files}
        except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:  # object arrays, pickles, a torn zip
            raise BundleError(f"probe file {name!r}: expected an .npz of plain numeric arrays, got one numpy cannot "
                              f"load without unpickling ({exc}); re-export the bundle") from None


def read_bundle(
    path: str | os.PathLike,
    trusted_keys: Iterable[str | bytes | os.PathLike] | None = None,
    member_limit_bytes: int = DEFAULT_MEMBER_LIMIT_BYTES,
    total_limit_bytes: int = DEFAULT_TOTAL_LIMIT_BYTES,
) -> Bundle:
    """Read, check and verify a bundle.

    With ``trusted_keys`` (public keys: raw bytes, 64 hex digits, PEM or OpenSSH, or files holding one;
    see :func:`~edge.bundle.signing.load_trusted_keys`) the bundle must carry a signature from one of
    them. ``member_limit_bytes`` caps each file, ``total_limit_bytes`` the bundle file. Raises
    :class:`BundleError` (unreadable, unsafe, schema), :class:`IntegrityError` (size or hash mismatch) or
    :class:`SignatureError`.
    """
    path = Path(path)
    source = str(path)
    keys = load_trusted_keys(trusted_keys) if trusted_keys is not None else None
    if keys is not None and not keys:
        raise SignatureError(f"{source}: a signature is required but no trusted keys were configured")
    fh, size = open_regular(path, "bundle", BundleError)
    with fh:
        if size > total_limit_bytes:
            raise BundleError(f"{source}: the bundle file is {size} bytes, over the total limit of "
                              f"{total_limit_bytes} bytes; pass a larger total_limit_bytes if it is genuine")
        with _open_tar(fh, source) as tar:
            try:
                members = _scan_headers(tar, source, member_limit_bytes)
                manifest_bytes, signed_by = _read_and_verify_manifest(tar, members, keys, source)
                manifest = _parse_manifest(manifest_bytes, source)
                _check_listing(manifest, members, source)
                blobs = {name: _read_data(tar, member, source) for name, member in members.items()}
            except (tarfile.TarError, EOFError, OSError) as exc:
                raise _corrupt(source, exc) from exc
    _check_hashes(manifest, blobs, source)
    return Bundle(path, manifest, blobs, signed_by)


_TAR_ERRORS = (tarfile.TarError, EOFError, OSError, ValueError, OverflowError)  # what reading a header can raise


def _open_tar(fh, source: str) -> tarfile.TarFile:
    try:
        return tarfile.open(fileobj=fh, mode="r:")
    except _TAR_ERRORS as exc:
        raise BundleError(
            f"{source}: not an edge bundle (expected a tar archive holding {MANIFEST_NAME}; {exc}). "
            "Is it truncated or a bare model file? Bare .onnx/.tflite files load with edge.runtime.load too."
        ) from exc


def _scan_headers(tar: tarfile.TarFile, source: str, member_limit_bytes: int) -> dict[str, tarfile.TarInfo]:
    """Every member's header by name, each checked by :func:`_check_member`; no member data is read."""
    members: dict[str, tarfile.TarInfo] = {}
    while (member := _next_header(tar, source)) is not None:
        if len(members) == MEMBER_COUNT_LIMIT:
            raise BundleError(f"{source}: bundle has more than {MEMBER_COUNT_LIMIT} members; expected "
                              f"{MANIFEST_NAME}, {SIGNATURE_NAME} and the files the manifest lists")
        _check_member(member, members, member_limit_bytes, source)
        members[member.name] = member
    return members


def _next_header(tar: tarfile.TarFile, source: str) -> tarfile.TarInfo | None:
    """The next member's header, None at the end. tarfile's header parsing can also raise ValueError (a
    PAX sparse map that is not numbers, a bad charset), which is turned into a BundleError here, where no
    BundleError (itself a ValueError) can be in flight."""
    try:
        return tar.next()
    except _TAR_ERRORS as exc:
        raise _corrupt(source, exc) from exc


def _corrupt(source: str, exc: BaseException) -> BundleError:
    return BundleError(f"{source}: archive is corrupt or truncated ({exc}); expected a complete tar as "
                       "`edge export` writes it; copy the bundle again")


def _read_and_verify_manifest(tar: tarfile.TarFile, members: dict[str, tarfile.TarInfo], keys: list[bytes] | None,
                              source: str) -> tuple[bytes, str | None]:
    """The bytes of ``manifest.json`` and the key id that signed it (None when no keys are required); both
    members are taken out of ``members``."""
    if MANIFEST_NAME not in members:
        raise BundleError(f"{source}: bundle has no {MANIFEST_NAME}; members are {sorted(members)}")
    manifest_bytes = _read_data(tar, members.pop(MANIFEST_NAME), source)
    sig_member = members.pop(SIGNATURE_NAME, None)
    if keys is None:
        return manifest_bytes, None
    sig_bytes = _read_data(tar, sig_member, source) if sig_member is not None else None
    return manifest_bytes, verify_signature(manifest_bytes, sig_bytes, keys, source)


def _parse_manifest(manifest_bytes: bytes, source: str) -> Manifest:
    if json_depth_exceeds(manifest_bytes, MANIFEST_DEPTH_LIMIT):
        raise BundleError(f"{source}: {MANIFEST_NAME} is nested deeper than {MANIFEST_DEPTH_LIMIT} levels; "
                          "expected a manifest as `edge export` writes it (under 10)")
    try:
        data = json.loads(manifest_bytes)
    except ValueError as exc:
        raise BundleError(f"{source}: {MANIFEST_NAME} is not valid JSON ({exc}); expected UTF-8 JSON as "
                          "`edge export` writes it") from exc
    return validate_manifest(data)


def _check_listing(manifest: Manifest, members: Mapping[str, tarfile.TarInfo], source: str) -> None:
    """The members (headers only) are exactly the manifest's artifacts, each of the recorded size."""
    listed = {a.file for a in manifest.artifacts}
    extra = sorted(set(members) - listed)
    if extra:
        raise BundleError(f"{source}: members {extra} are not listed in the manifest; refusing unlisted content")
    for art in manifest.artifacts:
        member = members.get(art.file)
        if member is None:
            raise IntegrityError(f"{source}: manifest lists {art.file!r} but the bundle does not contain it")
        if member.size != art.size_bytes:
            raise IntegrityError(f"{source}: {art.file}: the manifest records {art.size_bytes} bytes, the archive "
                                 f"holds {member.size}; the bundle is damaged or altered")


def _read_data(tar: tarfile.TarFile, member: tarfile.TarInfo, source: str) -> bytes:
    """A member's data, all of it (its header has passed :func:`_check_member`)."""
    fh = tar.extractfile(member)
    blob = fh.read(member.size) if fh is not None else b""
    if len(blob) != member.size:
        raise BundleError(f"{source}: member {member.name!r} is truncated ({len(blob)} of {member.size} bytes); "
                          "copy the bundle again")
    return blob


def _check_hashes(manifest: Manifest, blobs: Mapping[str, bytes], source: str) -> None:
    """Every artifact's data has the sha256 the manifest records."""
    for art in manifest.artifacts:
        digest = sha256_hex(blobs[art.file])
        if digest != art.sha256:
            raise IntegrityError(
                f"{source}: {art.file}: sha256 {digest[:16]}... does not match the manifest's {art.sha256[:16]}...; "
                "the bundle was altered or damaged in transfer"
            )


_MEMBER_CAPS = {MANIFEST_NAME: MANIFEST_LIMIT_BYTES, SIGNATURE_NAME: SIGNATURE_LIMIT_BYTES}


def _check_member(member: tarfile.TarInfo, seen: Mapping[str, Any], limit: int, source: str) -> None:
    """One header: a regular, non-sparse file with a flat, plain name, not seen before, under its cap."""
    name = member.name
    if member.issparse() or member.type == tarfile.GNUTYPE_SPARSE:
        raise BundleError(f"{source}: member {name!r} is a sparse file (it would expand to {member.size} bytes "
                          "from far fewer); bundles hold only plain regular files")
    if not member.isreg():
        kind = "link" if (member.issym() or member.islnk()) else "directory" if member.isdir() else "special file"
        raise BundleError(f"{source}: member {name!r} is a {kind}; bundles hold only regular files")
    if (name.startswith("/") or ".." in name.split("/") or "/" in name or "\\" in name
            or not SAFE_NAME.match(name)):
        raise BundleError(f"{source}: member name {name!r} is unsafe (absolute, '..', nested or odd characters)")
    if name in seen:
        raise BundleError(f"{source}: member {name!r} appears twice; refusing an ambiguous bundle")
    cap = _MEMBER_CAPS.get(name, limit)
    if member.size > cap:
        raise BundleError(f"{source}: member {name!r} is {member.size} bytes, over the {cap}-byte limit")
