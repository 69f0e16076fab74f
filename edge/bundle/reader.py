"""Reading a bundle: the tar's members into memory (never extracted, never unpickled), then the manifest,
its signature and every file's size and sha256 checked before anything uses them.

Each member must be a regular file with a flat, plain name, appear once and stay under a size limit
(:func:`_check_member`); members the manifest does not list are refused.
"""

from __future__ import annotations

import io
import json
import os
import tarfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping

from edge.bundle.manifest import (
    DEFAULT_MEMBER_LIMIT_BYTES,
    MANIFEST_LIMIT_BYTES,
    MANIFEST_NAME,
    SAFE_NAME,
    SIGNATURE_NAME,
    Manifest,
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
        import numpy as np

        with np.load(io.BytesIO(self.file(name)), allow_pickle=False) as npz:
            return {k: npz[k] for k in npz.files}


def read_bundle(
    path: str | os.PathLike,
    trusted_keys: Iterable[str | bytes | os.PathLike] | None = None,
    member_limit_bytes: int = DEFAULT_MEMBER_LIMIT_BYTES,
) -> Bundle:
    """Read, check and verify a bundle.

    With ``trusted_keys`` (public keys: raw bytes, hex, or files of hex) the bundle must carry a
    signature from one of them. Raises :class:`BundleError` (unreadable, unsafe, schema),
    :class:`IntegrityError` (size or hash mismatch) or :class:`SignatureError`.
    """
    path = Path(path)
    source = str(path)
    blobs = _read_members(path, source, member_limit_bytes)
    if MANIFEST_NAME not in blobs:
        raise BundleError(f"{source}: bundle has no {MANIFEST_NAME}; members are {sorted(blobs)}")
    manifest_bytes = blobs.pop(MANIFEST_NAME)
    sig_bytes = blobs.pop(SIGNATURE_NAME, None)
    signed_by = None
    keys = load_trusted_keys(trusted_keys) if trusted_keys is not None else []
    if trusted_keys is not None:
        if not keys:
            raise SignatureError(f"{source}: a signature is required but no trusted keys were configured")
        signed_by = verify_signature(manifest_bytes, sig_bytes, keys, source)
    try:
        data = json.loads(manifest_bytes)
    except ValueError as exc:
        raise BundleError(f"{source}: {MANIFEST_NAME} is not valid JSON ({exc})") from exc
    manifest = validate_manifest(data)
    _check_files(manifest, blobs, source)
    return Bundle(path, manifest, blobs, signed_by)


def _read_members(path: Path, source: str, member_limit_bytes: int) -> dict[str, bytes]:
    """Every member of the tar at ``path`` by name, each checked by :func:`_check_member` before it is read."""
    try:
        tar = tarfile.open(path, mode="r:")
    except FileNotFoundError:
        raise BundleError(f"{source}: no such bundle file") from None
    except (tarfile.TarError, OSError) as exc:
        raise BundleError(
            f"{source}: not an edge bundle (expected a tar archive holding {MANIFEST_NAME}; {exc}). "
            "Is it truncated or a bare model file? Bare .onnx/.tflite files load with edge.runtime.load too."
        ) from exc
    blobs: dict[str, bytes] = {}
    with tar:
        try:
            for member in tar:
                _check_member(member, blobs, member_limit_bytes, source)
                fh = tar.extractfile(member)
                blob = fh.read() if fh is not None else b""
                if len(blob) != member.size:
                    raise BundleError(
                        f"{source}: member {member.name!r} is truncated ({len(blob)} of {member.size} bytes)")
                blobs[member.name] = blob
        except (tarfile.TarError, EOFError, OSError) as exc:
            raise BundleError(f"{source}: archive is corrupt or truncated ({exc})") from exc
    return blobs


def _check_files(manifest: Manifest, blobs: Mapping[str, bytes], source: str) -> None:
    """The members are exactly the manifest's artifacts, each of the recorded size and sha256."""
    listed = {a.file for a in manifest.artifacts}
    extra = sorted(set(blobs) - listed)
    if extra:
        raise BundleError(f"{source}: members {extra} are not listed in the manifest; refusing unlisted content")
    for art in manifest.artifacts:
        blob = blobs.get(art.file)
        if blob is None:
            raise IntegrityError(f"{source}: manifest lists {art.file!r} but the bundle does not contain it")
        if len(blob) != art.size_bytes:
            raise IntegrityError(f"{source}: {art.file}: expected {art.size_bytes} bytes, found {len(blob)}; "
                                 "the bundle is damaged")
        digest = sha256_hex(blob)
        if digest != art.sha256:
            raise IntegrityError(
                f"{source}: {art.file}: sha256 {digest[:16]}... does not match the manifest's {art.sha256[:16]}...; "
                "the bundle was altered or damaged in transfer"
            )


def _check_member(member: tarfile.TarInfo, seen: Mapping[str, bytes], limit: int, source: str) -> None:
    name = member.name
    if not member.isreg():
        kind = "link" if (member.issym() or member.islnk()) else "directory" if member.isdir() else "special file"
        raise BundleError(f"{source}: member {name!r} is a {kind}; bundles hold only regular files")
    if (name.startswith("/") or ".." in name.split("/") or "/" in name or "\\" in name
            or not SAFE_NAME.match(name)):
        raise BundleError(f"{source}: member name {name!r} is unsafe (absolute, '..', nested or odd characters)")
    if name in seen:
        raise BundleError(f"{source}: member {name!r} appears twice; refusing an ambiguous bundle")
    cap = MANIFEST_LIMIT_BYTES if name == MANIFEST_NAME else limit
    if member.size > cap:
        raise BundleError(f"{source}: member {name!r} is {member.size} bytes, over the {cap}-byte limit")
