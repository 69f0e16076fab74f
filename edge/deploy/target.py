"""The install on a device: versioned bundles, an atomically switched ``current`` link, rollback, keep-N.

This is the one implementation of the install; ``edge flash`` uses it in-process for a local target
directory and runs *this same file* on a remote target over ssh (``python3 -c <this source> install
...``), so a robot needs only Python 3.7+ and sshd to receive a model. That is why the module uses the
standard library only (and edge's error classes when edge is importable).

Layout of a target directory (``DIR``, e.g. ``/home/pi/edge-models``)::

    DIR/edge-target.json     trust and retention, e.g.
                             {"require_signature": true, "trusted_keys": ["<64 hex>"], "keep_versions": 3}
    DIR/versions/0007-roll_sideslip-1.2.0-3f9a0c1b2d4e/
        bundle.edgebundle    the bundle, byte for byte as edge flash verified it (sha256 checked on arrival)
        install.json         id, seq, model name/version, sha256, size, previous id, signer, when, from where
    DIR/current -> versions/0007-...   the installed version: a relative symlink replaced by rename(2)
    DIR/.staging/            installs being written (left only by an interruption; removed by the next one)
    DIR/.uploads/            bundles copied by rsync/scp, waiting for ``install --upload``
    DIR/.lock                flock(2)-ed while an install or rollback runs (released by the kernel on kill)

An install writes the bundle and its install.json into a fresh directory under ``.staging``, fsyncs
both and the directory, renames it into ``versions/`` (fsync), creates ``.current-<id>.tmp`` pointing
at it and renames that over ``current`` (fsync of DIR). Until that last rename, ``current`` still names
the previous, complete version; after it, the new one, already on disk in full. So a kill, a power cut
or a full disk at any moment leaves a working install, and debris is swept by the next run.
``install.json`` records the version it replaced: ``rollback`` follows that link back one step, and
pruning keeps the current version and its ``keep_versions - 1`` predecessors. Sequence numbers make
every install a new directory, so re-flashing an older bundle never creates a cycle.

Test hook: with ``EDGE_FLASH_TEST_PAUSE_AT=<stage>`` in the environment a run stops at that stage
(writing the stage name to ``EDGE_FLASH_TEST_PAUSE_FILE``) until it is killed; the stages are
``locked, copying, staged, versioned, linked, switched``.

Example::

    target = Target("/home/pi/edge-models")
    with open("roll.edgebundle", "rb") as fh:
        result = target.install(fh, size_bytes, sha256_hex, {"name": "roll", "version": "1.2.0"})
    target.current_bundle_path()     # DIR/current/bundle.edgebundle
    target.rollback()                # back to the version it replaced
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import re
import shutil
import socket
import sys
import time

try:  # edge's error roles; the fallback only exists for runs on a target over ssh without edge installed
    from edge.errors import EdgeValueError, IntegrityError, OperationError
except ImportError:  # pragma: no cover - exercised by the remote agent on a bare target

    class OperationError(OSError):  # type: ignore[no-redef]
        pass

    class EdgeValueError(ValueError):  # type: ignore[no-redef]
        pass

    class IntegrityError(EdgeValueError):  # type: ignore[no-redef]
        pass


CONFIG_NAME = "edge-target.json"
VERSIONS_DIR = "versions"
CURRENT_LINK = "current"
STAGING_DIR = ".staging"
UPLOADS_DIR = ".uploads"
LOCK_NAME = ".lock"
BUNDLE_FILE = "bundle.edgebundle"
INSTALL_FILE = "install.json"
DEFAULT_KEEP_VERSIONS = 3
STAGES = ("locked", "copying", "staged", "versioned", "linked", "switched")
PAUSE_ENV = "EDGE_FLASH_TEST_PAUSE_AT"
PAUSE_FILE_ENV = "EDGE_FLASH_TEST_PAUSE_FILE"
CHUNK_BYTES = 1 << 20
UPLOAD_MAX_AGE_S = 24 * 3600.0  # uploads older than this are debris from an abandoned rsync/scp flash

_ID_RE = re.compile(r"^(\d{4,})-[A-Za-z0-9_.\-]+$")
_UNSAFE = re.compile(r"[^A-Za-z0-9_.\-]+")
_SHA_RE = re.compile(r"^[0-9a-f]{64}$")


def checkpoint(stage: str) -> None:
    """Pause here, forever, when the test hook names this stage (see the module docstring)."""
    if os.environ.get(PAUSE_ENV) != stage:
        return
    marker = os.environ.get(PAUSE_FILE_ENV)
    if marker:  # written whole, then renamed: whoever sees the file sees the stage
        with open(marker + ".tmp", "w") as fh:
            fh.write(stage)
        os.replace(marker + ".tmp", marker)
    sys.stderr.write("edge flash: paused at stage %r for a test (%s)\n" % (stage, PAUSE_ENV))
    sys.stderr.flush()
    while True:
        time.sleep(3600)


def _safe(text: str, limit: int = 40) -> str:
    return (_UNSAFE.sub("_", str(text)).strip("._-") or "model")[:limit]


def _fsync_dir(path: str) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_all(fd: int, data) -> None:
    view = memoryview(data)
    while view:
        n = os.write(fd, view)
        view = view[n:]


def _write_file_durably(path: str, data: bytes) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    try:
        _write_all(fd, data)
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_json_atomically(path: str, obj) -> None:
    tmp = "%s.tmp-%d" % (path, os.getpid())
    try:
        if os.path.lexists(tmp):
            os.unlink(tmp)
        _write_file_durably(tmp, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())
        os.replace(tmp, path)
        _fsync_dir(os.path.dirname(path) or ".")
    except BaseException:
        if os.path.lexists(tmp):
            os.unlink(tmp)
        raise


def _who() -> str:
    try:
        import pwd

        user = pwd.getpwuid(os.geteuid()).pw_name
    except (ImportError, KeyError):
        user = os.environ.get("USER", "?")
    return "%s (uid %d)" % (user, os.geteuid()) if hasattr(os, "geteuid") else user


def _free_bytes(path: str) -> int | None:
    try:
        st = os.statvfs(path)
    except (OSError, AttributeError):
        return None
    return st.f_bavail * st.f_frsize


# --------------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------------


class TargetConfig:
    """What a target demands of a bundle and how much history it keeps.

    ``require_signature``: only bundles signed by one of ``trusted_keys`` (Ed25519 public keys, 64 hex
    digits) are installed and loaded. ``keep_versions``: the current version plus its predecessors kept
    for rollback (>= 1).
    """

    def __init__(self, require_signature: bool = False, trusted_keys=(), keep_versions: int = DEFAULT_KEEP_VERSIONS):
        self.require_signature = bool(require_signature)
        self.trusted_keys = tuple(str(k).strip().lower() for k in trusted_keys)
        self.keep_versions = int(keep_versions)

    @classmethod
    def from_dict(cls, data, source: str = CONFIG_NAME) -> "TargetConfig":
        if not isinstance(data, dict):
            raise EdgeValueError("%s: expected a JSON object, got %s" % (source, type(data).__name__))
        problems = []
        unknown = sorted(set(data) - {"require_signature", "trusted_keys", "keep_versions", "comment"})
        if unknown:
            problems.append("unknown keys %s (expected require_signature, trusted_keys, keep_versions)" % unknown)
        req = data.get("require_signature", False)
        if not isinstance(req, bool):
            problems.append("require_signature: expected true or false, got %r" % (req,))
        keys = data.get("trusted_keys", [])
        if not isinstance(keys, list) or not all(isinstance(k, str) and re.fullmatch(r"[0-9a-fA-F]{64}", k.strip()) for k in keys):
            problems.append("trusted_keys: expected a list of Ed25519 public keys as 64 hex digits, got %r" % (keys,))
        keep = data.get("keep_versions", DEFAULT_KEEP_VERSIONS)
        if isinstance(keep, bool) or not isinstance(keep, int) or keep < 1:
            problems.append("keep_versions: expected an integer >= 1, got %r" % (keep,))
        if req is True and isinstance(keys, list) and not keys:
            problems.append("require_signature is true but trusted_keys is empty: nothing could ever be installed")
        if problems:
            raise EdgeValueError("%s: %s. Fix the file or rewrite it with `edge flash --init`." % (source, "; ".join(problems)))
        return cls(req, keys, keep)

    def to_dict(self) -> dict:
        return {"require_signature": self.require_signature, "trusted_keys": list(self.trusted_keys),
                "keep_versions": self.keep_versions}

    def __eq__(self, other) -> bool:
        return isinstance(other, TargetConfig) and self.to_dict() == other.to_dict()

    def __repr__(self) -> str:
        return "TargetConfig(%r)" % (self.to_dict(),)


# --------------------------------------------------------------------------------------------------
# Installed versions
# --------------------------------------------------------------------------------------------------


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


class Target:
    """A target directory on this machine (see the module docstring for the layout)."""

    def __init__(self, directory):
        self.directory = os.path.abspath(os.path.expanduser(os.fspath(directory)))
        self._lock_fd = None

    # -- paths ------------------------------------------------------------------------------------

    def _p(self, *parts: str) -> str:
        return os.path.join(self.directory, *parts)

    @property
    def current_link(self) -> str:
        return self._p(CURRENT_LINK)

    def current_bundle_path(self) -> str | None:
        """``DIR/current/bundle.edgebundle`` resolved to its version directory, or None when nothing is installed."""
        v = self.current()
        return v.bundle_path if v is not None else None

    # -- reading ----------------------------------------------------------------------------------

    def config(self) -> TargetConfig:
        """The target's configuration; defaults (no signature, keep 3) when edge-target.json is absent."""
        path = self._p(CONFIG_NAME)
        try:
            with open(path) as fh:
                text = fh.read()
        except FileNotFoundError:
            return TargetConfig()
        except OSError as exc:
            raise self._os_error(exc, "reading " + path) from exc
        try:
            data = json.loads(text)
        except ValueError as exc:
            raise EdgeValueError("%s: not valid JSON (%s)" % (path, exc)) from exc
        return TargetConfig.from_dict(data, path)

    def has_config(self) -> bool:
        return os.path.exists(self._p(CONFIG_NAME))

    def write_config(self, config: TargetConfig) -> None:
        self._ensure_dirs()
        try:
            _write_json_atomically(self._p(CONFIG_NAME), config.to_dict())
        except OSError as exc:
            raise self._os_error(exc, "writing " + CONFIG_NAME) from exc

    def current_id(self) -> str | None:
        """The version id ``current`` points at (one readlink), or None when nothing is installed."""
        try:
            link = os.readlink(self.current_link)
        except FileNotFoundError:
            return None
        except OSError as exc:
            if exc.errno == errno.EINVAL:
                raise OperationError("%s exists but is not a symlink; edge manages it as a link to versions/<id>. "
                                     "Move it away and flash again." % self.current_link) from exc
            raise self._os_error(exc, "reading the current link") from exc
        return os.path.basename(link.rstrip("/"))

    def version(self, version_id: str) -> InstalledVersion | None:
        path = self._p(VERSIONS_DIR, version_id)
        try:
            with open(os.path.join(path, INSTALL_FILE)) as fh:
                return InstalledVersion(path, json.load(fh))
        except (OSError, ValueError):
            return None

    def current(self) -> InstalledVersion | None:
        vid = self.current_id()
        if vid is None:
            return None
        v = self.version(vid)
        if v is None:
            raise OperationError("%s points to %s, which is missing or has no readable %s; flash a bundle again "
                                 "or roll back" % (self.current_link, vid, INSTALL_FILE))
        return v

    def versions(self) -> list:
        """Every complete version on disk, oldest first."""
        root = self._p(VERSIONS_DIR)
        try:
            names = os.listdir(root)
        except FileNotFoundError:
            return []
        found = []
        for name in names:
            if _ID_RE.match(name):
                v = self.version(name)
                if v is not None:
                    found.append(v)
        return sorted(found, key=lambda v: (int(v.seq or 0), v.id))

    def chain(self, start: InstalledVersion | None = None) -> list:
        """The current version (or ``start``) and the versions it replaced, newest first, as far as kept."""
        out = []
        v = start if start is not None else self.current()
        seen = set()
        while v is not None and v.id not in seen:
            out.append(v)
            seen.add(v.id)
            v = self.version(v.previous) if v.previous else None
        return out

    def status(self) -> dict:
        """What a flasher needs to know before copying: config, current version, free space."""
        cur = None
        problem = None
        try:
            v = self.current()
            cur = v.to_dict() if v is not None else None
        except OperationError as exc:
            problem = str(exc)
        return {
            "directory": self.directory,
            "exists": os.path.isdir(self.directory),
            "config": self.config().to_dict(),
            "has_config": self.has_config(),
            "current": cur,
            "current_problem": problem,
            "free_bytes": _free_bytes(self.directory if os.path.isdir(self.directory) else os.path.dirname(self.directory)),
            "python": sys.version.split()[0],
            "host": socket.gethostname(),
            "user": _who(),
        }

    # -- locking and housekeeping -----------------------------------------------------------------

    def _ensure_dirs(self) -> None:
        try:
            for d in (self.directory, self._p(VERSIONS_DIR), self._p(STAGING_DIR), self._p(UPLOADS_DIR)):
                os.makedirs(d, exist_ok=True)
        except OSError as exc:
            raise self._os_error(exc, "creating the target directory") from exc

    def _lock(self) -> None:
        import fcntl

        self._ensure_dirs()
        path = self._p(LOCK_NAME)
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise self._os_error(exc, "opening the lock file") from exc
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            holder = os.read(fd, 200).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            if exc.errno in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                raise OperationError("%s: another edge flash is installing here (%s); wait for it to finish"
                                     % (self.directory, holder)) from exc
            raise self._os_error(exc, "locking the target") from exc
        os.ftruncate(fd, 0)
        os.write(fd, ("pid %d on %s since %s\n" % (os.getpid(), socket.gethostname(), time.strftime("%Y-%m-%d %H:%M:%S"))).encode())
        self._lock_fd = fd
        checkpoint("locked")

    def _unlock(self) -> None:
        fd, self._lock_fd = self._lock_fd, None
        if fd is not None:
            os.close(fd)  # closing releases the flock

    def _sweep(self) -> list:
        """Remove what interrupted runs left: staging dirs, temporary links, stale uploads. Under the lock."""
        removed = []
        staging = self._p(STAGING_DIR)
        for name in os.listdir(staging):
            shutil.rmtree(os.path.join(staging, name), ignore_errors=True)
            removed.append(os.path.join(STAGING_DIR, name))
        for name in os.listdir(self.directory):
            if name.startswith(".current-") and name.endswith(".tmp"):
                os.unlink(self._p(name))
                removed.append(name)
        uploads = self._p(UPLOADS_DIR)
        now = time.time()
        for name in os.listdir(uploads):
            p = os.path.join(uploads, name)
            try:
                if now - os.lstat(p).st_mtime > UPLOAD_MAX_AGE_S:
                    os.unlink(p)
                    removed.append(os.path.join(UPLOADS_DIR, name))
            except OSError:
                pass
        return removed

    def _next_seq(self) -> int:
        seqs = [0]
        for name in os.listdir(self._p(VERSIONS_DIR)):
            m = _ID_RE.match(name)
            if m:
                seqs.append(int(m.group(1)))
        return max(seqs) + 1

    # -- switching --------------------------------------------------------------------------------

    def _switch(self, version_id: str) -> None:
        """Point ``current`` at ``versions/<version_id>`` with one rename(2), then make it durable."""
        tmp = self._p(".current-%s.tmp" % version_id)
        if os.path.lexists(tmp):
            os.unlink(tmp)
        os.symlink(os.path.join(VERSIONS_DIR, version_id), tmp)
        checkpoint("linked")
        if os.path.isdir(self.current_link) and not os.path.islink(self.current_link):
            os.unlink(tmp)
            raise OperationError("%s is a real directory, not edge's link; move it away and flash again" % self.current_link)
        os.replace(tmp, self.current_link)
        _fsync_dir(self.directory)
        checkpoint("switched")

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
            raise OperationError("%s: the uploaded bundle is missing (%s); the copy did not complete" % (path, exc)) from exc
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
        free = _free_bytes(self.directory)
        need = size_bytes + 64 * 1024
        if free is not None and free < need:
            raise OperationError(
                "%s: not enough space for the bundle (%d bytes needed, %d free); the installed version %s is "
                "unchanged. Free space, or lower keep_versions in %s."
                % (self.directory, need, free, previous.id if previous else "(none)", CONFIG_NAME)
            )
        seq = self._next_seq()
        vid = "%04d-%s-%s-%s" % (seq, _safe(meta.get("name", "model")), _safe(meta.get("version", "0"), 24), sha256[:12])
        stage_dir = self._p(STAGING_DIR, vid)
        final_dir = self._p(VERSIONS_DIR, vid)
        doing = "writing the bundle into " + STAGING_DIR
        try:
            os.mkdir(stage_dir, 0o755)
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
            _fsync_dir(stage_dir)
            checkpoint("staged")
            doing = "moving the staged version into " + VERSIONS_DIR
            os.rename(stage_dir, final_dir)
            _fsync_dir(self._p(VERSIONS_DIR))
            _fsync_dir(self._p(STAGING_DIR))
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
        warnings = []
        try:
            pruned = self._prune()
        except OSError as exc:  # the install itself is complete; old versions simply stay for now
            pruned = []
            warnings.append("could not remove old versions: %s" % exc)
        installed = self.version(vid)
        return {"installed": installed.to_dict(), "previous": previous.to_dict() if previous else None,
                "pruned": pruned, "swept": swept, "already_current": False, "directory": self.directory,
                "warnings": warnings}

    def _receive(self, stream, path: str, size_bytes: int, sha256: str) -> None:
        digest = hashlib.sha256()
        written = 0
        halfway = size_bytes // 2
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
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
                    "installed version is unchanged; flash again." % (self.directory, digest.hexdigest()[:12], sha256[:12])
                )
            os.fsync(fd)
        finally:
            os.close(fd)

    def _prune(self) -> list:
        """Keep the current version and its predecessors up to ``keep_versions``; remove the rest."""
        keep = max(1, self.config().keep_versions)
        kept = {v.id for v in self.chain()[:keep]}
        removed = []
        for v in self.versions():
            if v.id not in kept:
                shutil.rmtree(v.path, ignore_errors=True)
                removed.append(v.id)
        if removed:
            _fsync_dir(self._p(VERSIONS_DIR))
        return removed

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
                    "%s: %s replaced %s, which is no longer kept (keep_versions=%d in %s); flash the older bundle instead"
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

    # -- errors -----------------------------------------------------------------------------------

    def _os_error(self, exc: OSError, doing: str, unchanged: InstalledVersion | None = None) -> OperationError:
        kept = ""
        if unchanged is not None:
            kept = " The installed version %s is unchanged." % unchanged.id
        if exc.errno in (errno.ENOSPC, errno.EDQUOT):
            free = _free_bytes(self.directory)
            return OperationError(
                "%s: no space left on the device while %s (%s bytes free).%s Free space, or lower keep_versions in %s."
                % (self.directory, doing, free if free is not None else "?", kept, CONFIG_NAME)
            )
        if exc.errno in (errno.EACCES, errno.EPERM):
            return OperationError(
                "%s: permission denied while %s (%s) as %s.%s Make the directory writable for this user "
                "(sudo chown -R <user> %s) or choose a target directory the user owns."
                % (self.directory, doing, exc.filename or exc, _who(), kept, self.directory)
            )
        if exc.errno == errno.EROFS:
            return OperationError("%s: the file system is read-only (%s).%s Remount it read-write or choose another directory."
                                  % (self.directory, doing, kept))
        return OperationError("%s: %s failed: %s.%s" % (self.directory, doing, exc, kept))


def stream_drain(stream) -> None:
    """Read a stream to its end (a remote sender must be allowed to finish writing)."""
    while stream.read(CHUNK_BYTES):
        pass


# --------------------------------------------------------------------------------------------------
# Agent: the command line this file offers when run on a target (locally or as `python3 -c` over ssh)
# --------------------------------------------------------------------------------------------------


def _error_payload(exc: BaseException) -> dict:
    kinds = [c.__name__ for c in type(exc).__mro__]
    kind = next((k for k in ("IntegrityError", "EdgeValueError", "OperationError") if k in kinds), "OperationError")
    return {"error": {"type": kind, "message": str(exc)}}


def agent_main(argv) -> int:
    """``status|list|install|rollback|init DIR [options]``; prints one JSON object on stdout."""
    import argparse

    p = argparse.ArgumentParser(prog="edge-target-agent")
    p.add_argument("command", choices=("status", "list", "install", "rollback", "init"))
    p.add_argument("directory")
    p.add_argument("--size", type=int)
    p.add_argument("--sha256")
    p.add_argument("--meta", default="{}", help="JSON: name, version, signed_by, source")
    p.add_argument("--upload", help="install DIR/.uploads/<name> instead of stdin")
    p.add_argument("--config", help="JSON config for init")
    p.add_argument("--prepare-upload", action="store_true", help="status: also create the uploads directory")
    args = p.parse_args(argv)
    target = Target(args.directory)
    try:
        if args.command == "status":
            if args.prepare_upload:
                target._ensure_dirs()
            out = target.status()
        elif args.command == "list":
            cur = target.current_id()
            out = {"directory": target.directory, "current": cur,
                   "versions": [v.to_dict() for v in target.versions()]}
        elif args.command == "install":
            meta = json.loads(args.meta)
            if args.upload:
                out = target.install_upload(args.upload, meta, args.sha256)
            else:
                out = target.install(sys.stdin.buffer, args.size, args.sha256, meta)
        elif args.command == "rollback":
            out = target.rollback()
        else:
            target.write_config(TargetConfig.from_dict(json.loads(args.config or "{}"), "--config"))
            out = target.status()
    except (OSError, ValueError) as exc:
        sys.stdout.write(json.dumps(_error_payload(exc)) + "\n")
        return 1
    sys.stdout.write(json.dumps(out) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(agent_main(sys.argv[1:]))
