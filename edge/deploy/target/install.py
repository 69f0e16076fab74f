"""Installing and rolling back: :class:`Target` receives a bundle into ``.staging``, checks its size and
sha256, moves it into ``versions/`` and switches ``current`` (the order that makes a kill at any moment
harmless is in :mod:`edge.deploy.target`), then prunes old versions; ``rollback`` goes back one step.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time

from .base import (
    _SHA_RE,
    BUNDLE_FILE,
    CHUNK_BYTES,
    CONFIG_NAME,
    DIR_MODE,
    INSTALL_FILE,
    STAGING_DIR,
    UPLOADS_DIR,
    VERSIONS_DIR,
    EdgeValueError,
    IntegrityError,
    OperationError,
    _create_file,
    _free_bytes,
    _make_dir,
    _safe,
    _who,
    _write_all,
    _write_file_durably,
    checkpoint,
    fsync_dir,
    stream_drain,
)
from .directory import TargetDirectory
from .versions import InstalledVersion


class Target(TargetDirectory):
    """A target directory on this machine (see :mod:`edge.deploy.target` for the layout): read it, install
    a bundle into it, roll it back."""

    # -- install ----------------------------------------------------------------------------------

    def install(self, stream, size_bytes: int, sha256: str, meta: dict | None = None) -> dict:
        """Install the bundle read from ``stream`` (a binary file object), which must be exactly
        ``size_bytes`` long and hash to ``sha256``; ``meta`` gives name, version, signed_by, source.

        Returns a dict: ``installed`` (the new version), ``previous``, ``pruned`` (ids removed),
        ``swept`` (debris removed), ``already_current`` (True when this bundle was current already:
        nothing is changed). Raises OperationError (space, permission, lock), IntegrityError (the
        bytes that arrived are not the ones announced).
        """
        meta = dict(meta or {})
        if not _SHA_RE.match(str(sha256)):
            raise EdgeValueError("sha256: expected 64 lowercase hex digits, got %r" % (sha256,))
        if isinstance(size_bytes, bool) or not isinstance(size_bytes, int) or size_bytes <= 0:
            raise EdgeValueError("size_bytes: expected a positive integer, got %r" % (size_bytes,))
        self._lock()
        try:
            return self._install_locked(stream, size_bytes, sha256, meta)
        finally:
            self._unlock()

    def install_upload(self, upload_name: str, meta: dict | None = None, sha256: str | None = None) -> dict:
        """Install a bundle that rsync/scp left in ``DIR/.uploads/<upload_name>`` (it is hashed again)."""
        if "/" in upload_name or upload_name.startswith("."):
            raise EdgeValueError("upload name must be a plain file name, got %r" % (upload_name,))
        path = self._p(UPLOADS_DIR, upload_name)
        try:
            size = os.path.getsize(path)
            fh = open(path, "rb")
        except OSError as exc:
            raise OperationError("%s: the uploaded bundle is missing (%s); the copy did not complete"
                                 % (path, exc)) from exc
        with fh:
            result = self.install(fh, size, sha256 or upload_name.split(".")[0], meta)
        try:
            os.unlink(path)
        except OSError:
            pass
        return result

    def _install_locked(self, stream, size_bytes: int, sha256: str, meta: dict) -> dict:
        swept = self._sweep()
        try:
            previous = self.current()
        except OperationError:
            previous = None  # a dangling `current` (its version deleted by hand): this install repairs it
        if previous is not None and previous.sha256 == sha256:
            stream_drain(stream)
            return {"installed": previous.to_dict(), "previous": None, "pruned": [], "swept": swept,
                    "already_current": True, "directory": self.directory, "warnings": []}
        self._check_space(size_bytes, previous)
        seq = self._next_seq()
        vid = "%04d-%s-%s-%s" % (seq, _safe(meta.get("name", "model")), _safe(meta.get("version", "0"), 24),
                                 sha256[:12])
        self._install_version(stream, vid, seq, size_bytes, sha256, meta, previous)
        warnings = []
        try:
            pruned, not_removed = self._prune()
            warnings.extend(not_removed)
        except OSError as exc:  # the install itself is complete; old versions simply stay for now
            pruned = []
            warnings.append("could not remove old versions: %s" % exc)
        installed = self.version(vid)
        return {"installed": installed.to_dict(), "previous": previous.to_dict() if previous else None,
                "pruned": pruned, "swept": swept, "already_current": False, "directory": self.directory,
                "warnings": warnings}

    def _check_space(self, size_bytes: int, previous: InstalledVersion | None) -> None:
        free = _free_bytes(self.directory)
        need = size_bytes + 64 * 1024
        if free is not None and free < need:
            raise OperationError(
                "%s: not enough space for the bundle (%d bytes needed, %d free); the installed version %s is "
                "unchanged. Free space, or lower keep_versions in %s."
                % (self.directory, need, free, previous.id if previous else "(none)", CONFIG_NAME)
            )

    def _install_version(self, stream, vid: str, seq: int, size_bytes: int, sha256: str, meta: dict,
                         previous: InstalledVersion | None) -> None:
        """Receive the bundle and write its install.json into ``.staging/<vid>``, move that into ``versions/``
        and switch ``current`` to it, each step durable; on any failure remove what it made."""
        stage_dir = self._p(STAGING_DIR, vid)
        final_dir = self._p(VERSIONS_DIR, vid)
        doing = "writing the bundle into " + STAGING_DIR
        try:
            _make_dir(stage_dir, DIR_MODE, exist_ok=False)
            self._receive(stream, os.path.join(stage_dir, BUNDLE_FILE), size_bytes, sha256)
            info = {
                "id": vid, "seq": seq, "name": meta.get("name"), "version": meta.get("version"),
                "sha256": sha256, "size_bytes": size_bytes,
                "previous": previous.id if previous is not None else None,
                "signed_by": meta.get("signed_by"), "installed_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                "installed_by": meta.get("installed_by") or _who(), "source": meta.get("source"),
            }
            doing = "writing " + INSTALL_FILE
            _write_file_durably(os.path.join(stage_dir, INSTALL_FILE), (json.dumps(info, indent=2) + "\n").encode())
            fsync_dir(stage_dir)
            checkpoint("staged")
            doing = "moving the staged version into " + VERSIONS_DIR
            os.rename(stage_dir, final_dir)
            fsync_dir(self._p(VERSIONS_DIR))
            fsync_dir(self._p(STAGING_DIR))
            checkpoint("versioned")
            doing = "switching the current link"
            self._switch(vid)
        except BaseException as exc:
            # Nothing below `current` changed unless the rename over it happened, and then the new version
            # is complete: either way only debris remains, which goes now (or at the next run if killed).
            shutil.rmtree(stage_dir, ignore_errors=True)
            try:
                switched = self.current_id() == vid
            except OSError:
                switched = False
            if not switched:
                shutil.rmtree(final_dir, ignore_errors=True)
            tmp = self._p(".current-%s.tmp" % vid)
            if os.path.lexists(tmp):
                os.unlink(tmp)
            if isinstance(exc, OSError) and not isinstance(exc, OperationError):
                raise self._os_error(exc, doing, previous) from exc
            raise

    def _receive(self, stream, path: str, size_bytes: int, sha256: str) -> None:
        digest = hashlib.sha256()
        written = 0
        halfway = size_bytes // 2
        fd = _create_file(path)
        try:
            paused = False
            while written < size_bytes:
                want = min(CHUNK_BYTES, size_bytes - written)
                if not paused and halfway > written:
                    want = min(want, halfway - written)  # stop exactly halfway once, for the "copying" hook
                chunk = stream.read(want)
                if not chunk:
                    break
                digest.update(chunk)
                _write_all(fd, chunk)
                written += len(chunk)
                if not paused and written >= halfway:
                    paused = True
                    checkpoint("copying")
            extra = stream.read(1) if written == size_bytes else b""
            if written != size_bytes or extra:
                raise IntegrityError(
                    "%s: received %s bytes, expected %d; the transfer was cut short or the file changed while "
                    "copying. The installed version is unchanged; flash again."
                    % (self.directory, "more than %d" % size_bytes if extra else str(written), size_bytes)
                )
            if digest.hexdigest() != sha256:
                raise IntegrityError(
                    "%s: the received bundle hashes to %s..., expected %s...; it was damaged in transfer. The "
                    "installed version is unchanged; flash again."
                    % (self.directory, digest.hexdigest()[:12], sha256[:12])
                )
            os.fsync(fd)
        finally:
            os.close(fd)

    def _prune(self) -> tuple:
        """Keep the current version and its predecessors up to ``keep_versions``; remove the rest.
        Returns (the ids removed, a warning for each version that could not be removed entirely: it is
        not reported as removed, stays listed and is tried again at the next install)."""
        keep = max(1, self.config().keep_versions)
        kept = {v.id for v in self.chain()[:keep]}
        removed, not_removed = [], []
        for v in self.versions():
            if v.id not in kept:
                try:
                    shutil.rmtree(v.path)
                except OSError as exc:
                    not_removed.append("could not remove old version %s (%s); it stays and the next install "
                                       "tries again" % (v.id, exc))
                    continue
                removed.append(v.id)
        if removed:
            fsync_dir(self._p(VERSIONS_DIR))
        return removed, not_removed

    # -- rollback ---------------------------------------------------------------------------------

    def rollback(self) -> dict:
        """Switch ``current`` back to the version it replaced (checked byte for byte first)."""
        if not os.path.isdir(self.directory):
            raise OperationError("%s: no such target directory, so there is nothing to roll back" % self.directory)
        self._lock()
        try:
            self._sweep()
            cur = self.current()
            if cur is None:
                raise OperationError("%s: nothing is installed, so there is nothing to roll back" % self.directory)
            if not cur.previous:
                raise OperationError("%s: %s is the first version installed here; there is no earlier one to go back to"
                                     % (self.directory, cur.id))
            prev = self.version(cur.previous)
            if prev is None:
                raise OperationError(
                    "%s: %s replaced %s, which is no longer kept (keep_versions=%d in %s); "
                    "flash the older bundle instead"
                    % (self.directory, cur.id, cur.previous, self.config().keep_versions, CONFIG_NAME)
                )
            prev.check_bundle()
            try:
                self._switch(prev.id)
            except OSError as exc:
                if isinstance(exc, OperationError):
                    raise
                raise self._os_error(exc, "switching the current link", cur) from exc
            return {"installed": prev.to_dict(), "previous": cur.to_dict(), "directory": self.directory}
        finally:
            self._unlock()
