"""Writing a bundle: fill in each artifact's size and sha256, validate, sign, and write the tar atomically."""

from __future__ import annotations

import copy
import io
import json
import os
import tarfile
import tempfile
from pathlib import Path
from typing import Any, Mapping

from edge.bundle.manifest import FORMAT_NAME, MANIFEST_NAME, SCHEMA_VERSION, SIGNATURE_NAME, sha256_hex
from edge.bundle.schema import validate_manifest
from edge.bundle.signing import sign_manifest
from edge.errors import BundleError


def write_bundle(
    path: str | os.PathLike,
    manifest: Mapping[str, Any],
    files: Mapping[str, bytes | str | os.PathLike],
    signing_key=None,
) -> Path:
    """Write a bundle atomically (temporary file, fsync, rename) and return its path.

    ``manifest`` is the manifest dict; its ``artifacts`` entries need ``file``, ``role``, ``format``
    and (for models) ``precision`` and ``tensor_map``: ``size_bytes`` and ``sha256`` are filled in from
    ``files`` (name -> bytes or a path). Every file must be listed as an artifact and vice versa.
    ``format``/``schema_version`` are set here. The result is validated before anything is written.
    """
    contents = {name: (data if isinstance(data, bytes) else Path(data).read_bytes()) for name, data in files.items()}
    data, listed = _complete_manifest(manifest, contents)
    validate_manifest(data)
    manifest_bytes = json.dumps(data, indent=2, sort_keys=False).encode() + b"\n"
    members = [(MANIFEST_NAME, manifest_bytes)]
    if signing_key is not None:
        members.append((SIGNATURE_NAME, sign_manifest(manifest_bytes, signing_key)))
    members += [(name, contents[name]) for name in listed]
    path = Path(path)
    _write_tar_atomically(path, members)
    return path


def _complete_manifest(manifest: Mapping[str, Any], contents: Mapping[str, bytes]) -> tuple[dict[str, Any], list]:
    """A copy of ``manifest`` with format, schema version and every artifact's size and sha256; and the
    artifact file names in manifest order. Every file must be listed, and every listed file given."""
    data = copy.deepcopy(dict(manifest))
    data["format"] = FORMAT_NAME
    data["schema_version"] = SCHEMA_VERSION
    listed = []
    for art in data.get("artifacts", []):
        name = art.get("file")
        listed.append(name)
        if name not in contents:
            raise BundleError(
                f"manifest lists artifact {name!r} but no file was given for it; given: {sorted(contents)}")
        art["size_bytes"] = len(contents[name])
        art["sha256"] = sha256_hex(contents[name])
    unlisted = sorted(set(contents) - set(listed))
    if unlisted:
        raise BundleError(f"files {unlisted} are not listed in manifest.artifacts; list every file the bundle carries")
    return data, listed


def _write_tar_atomically(path: Path, members: list[tuple[str, bytes]]) -> None:
    """An uncompressed PAX tar of ``members`` (name, bytes), in order, written beside ``path`` then renamed."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            with tarfile.open(fileobj=fh, mode="w", format=tarfile.PAX_FORMAT) as tar:
                for name, blob in members:
                    info = tarfile.TarInfo(name)
                    info.size = len(blob)
                    info.mode = 0o644
                    info.mtime = 0  # reproducible bytes for the same content
                    tar.addfile(info, io.BytesIO(blob))
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
