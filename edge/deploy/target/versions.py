"""One installed version: a directory under ``versions/`` holding the bundle and its ``install.json``."""

from __future__ import annotations

import hashlib
import os

from .base import BUNDLE_FILE, CHUNK_BYTES, IntegrityError


class InstalledVersion:
    """One directory under ``versions/``, as its install.json describes it."""

    FIELDS = ("id", "seq", "name", "version", "sha256", "size_bytes", "previous", "signed_by", "installed_at",
              "installed_by", "source")

    def __init__(self, path: str, info: dict):
        self.path = path
        self.info = dict(info)
        for f in self.FIELDS:
            setattr(self, f, self.info.get(f))

    @property
    def bundle_path(self) -> str:
        return os.path.join(self.path, BUNDLE_FILE)

    def to_dict(self) -> dict:
        d = {f: self.info.get(f) for f in self.FIELDS}
        d["path"] = self.path
        return d

    def check_bundle(self) -> None:
        """Re-hash the stored bundle against install.json; raises IntegrityError when it differs."""
        digest = hashlib.sha256()
        size = 0
        try:
            with open(self.bundle_path, "rb") as fh:
                for chunk in iter(lambda: fh.read(CHUNK_BYTES), b""):
                    digest.update(chunk)
                    size += len(chunk)
        except OSError as exc:
            raise IntegrityError("%s: cannot read the stored bundle (%s)" % (self.bundle_path, exc)) from exc
        if size != self.size_bytes or digest.hexdigest() != self.sha256:
            raise IntegrityError(
                "%s: stored bundle is damaged (%d bytes, sha256 %s..., install.json says %s bytes, %s...)"
                % (self.bundle_path, size, digest.hexdigest()[:12], self.size_bytes, str(self.sha256)[:12])
            )

    def __repr__(self) -> str:
        return "<InstalledVersion %s>" % self.id
