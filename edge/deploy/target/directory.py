"""A target directory's state: its paths, configuration and versions, the ``current`` link and its
atomic switch, the install lock, the sweep of interrupted runs' debris, and OSErrors turned into
messages that say what to do. :class:`~edge.deploy.target.install.Target` adds installing and rollback.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import socket
import sys
import time

from .base import (
    _ID_RE,
    CONFIG_NAME,
    CURRENT_LINK,
    DIR_MODE,
    INSTALL_FILE,
    LOCK_NAME,
    PRIVATE_DIR_MODE,
    STAGING_DIR,
    UPLOAD_MAX_AGE_S,
    UPLOADS_DIR,
    VERSIONS_DIR,
    EdgeValueError,
    OperationError,
    _create_file,
    _free_bytes,
    _make_dir,
    _who,
    _write_json_atomically,
    checkpoint,
    fsync_dir,
)
from .config import TargetConfig
from .versions import InstalledVersion


class TargetDirectory:
    """A target directory on this machine, read and switched (the layout: :mod:`edge.deploy.target`)."""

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
            "free_bytes": _free_bytes(self.directory if os.path.isdir(self.directory)
                                      else os.path.dirname(self.directory)),
            "python": sys.version.split()[0],
            "host": socket.gethostname(),
            "user": _who(),
        }

    # -- locking and housekeeping -----------------------------------------------------------------

    def _ensure_dirs(self) -> None:
        """Make the target directory (only it: its parent must exist) and its subdirectories, modes as in
        :mod:`~edge.deploy.target.base`."""
        try:
            _make_dir(self.directory, DIR_MODE)
        except FileNotFoundError as exc:
            raise OperationError("%s: its parent directory does not exist; edge makes only the target directory "
                                 "itself. Check the path, or create the parent first (mkdir -p %s)"
                                 % (self.directory, os.path.dirname(self.directory))) from exc
        except OSError as exc:
            raise self._os_error(exc, "creating the target directory") from exc
        try:
            for d, mode in ((VERSIONS_DIR, DIR_MODE), (STAGING_DIR, PRIVATE_DIR_MODE), (UPLOADS_DIR, PRIVATE_DIR_MODE)):
                _make_dir(self._p(d), mode)
        except OSError as exc:
            raise self._os_error(exc, "creating the target directory") from exc

    def _lock(self) -> None:
        import fcntl

        self._ensure_dirs()
        path = self._p(LOCK_NAME)
        try:
            try:
                fd = _create_file(path, os.O_RDWR)
            except FileExistsError:
                fd = os.open(path, os.O_RDWR)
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
        holder = "pid %d on %s since %s\n" % (os.getpid(), socket.gethostname(), time.strftime("%Y-%m-%d %H:%M:%S"))
        os.write(fd, holder.encode())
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
            raise OperationError("%s is a real directory, not edge's link; move it away and flash again"
                                 % self.current_link)
        os.replace(tmp, self.current_link)
        fsync_dir(self.directory)
        checkpoint("switched")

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
            return OperationError("%s: the file system is read-only (%s).%s Remount it read-write or choose "
                                  "another directory." % (self.directory, doing, kept))
        return OperationError("%s: %s failed: %s.%s" % (self.directory, doing, exc, kept))

