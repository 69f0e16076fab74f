"""The target's names and limits, edge's error roles (or stand-ins on a bare robot), the test hook
(:func:`checkpoint`) and the durable-write primitives every install step uses (fsync of files and
directories, atomic JSON, a stream read to its end).
"""

from __future__ import annotations

import json
import os
import re
import sys
import time

try:  # edge's error roles; the fallback only exists for runs on a target over ssh without edge installed
    from edge.errors import EdgeValueError as EdgeValueError  # `as`: re-exported to the sibling modules
    from edge.errors import IntegrityError as IntegrityError
    from edge.errors import OperationError as OperationError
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
# The modes of what an install creates, whatever the umask: the app that loads the model may run as another
# user than the one who flashes (a service account), so the target, versions/ and each version are readable
# by all (a bundle is verified, not secret); only the installer itself uses .staging/ and .uploads/ (half
# written bundles), so they are private. An existing target directory keeps the mode its owner gave it.
DIR_MODE = 0o755
PRIVATE_DIR_MODE = 0o700
FILE_MODE = 0o644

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


def fsync_dir(path: str) -> None:
    """Make a rename or a new entry in the directory ``path`` durable (fsync of the directory itself):
    without it a power cut can lose a rename whose file data was already fsynced."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _make_dir(path: str, mode: int, exist_ok: bool = True) -> bool:
    """Create the directory ``path`` with exactly ``mode`` (mkdir's mode is masked by the umask, so it is set
    again after); an existing directory is left as it is. Returns whether it was created."""
    try:
        os.mkdir(path, mode)
    except FileExistsError:
        if exist_ok and os.path.isdir(path):
            return False
        raise
    os.chmod(path, mode)
    return True


def _create_file(path: str, flags: int = os.O_WRONLY) -> int:
    """A new file (never an existing one) with mode :data:`FILE_MODE` whatever the umask; returns its fd."""
    fd = os.open(path, flags | os.O_CREAT | os.O_EXCL, FILE_MODE)
    try:
        os.fchmod(fd, FILE_MODE)
    except BaseException:
        os.close(fd)
        raise
    return fd


def _write_all(fd: int, data) -> None:
    view = memoryview(data)
    while view:
        n = os.write(fd, view)
        view = view[n:]


def _write_file_durably(path: str, data: bytes) -> None:
    fd = _create_file(path)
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
        fsync_dir(os.path.dirname(path) or ".")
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



def stream_drain(stream) -> None:
    """Read a stream to its end (a remote sender must be allowed to finish writing)."""
    while stream.read(CHUNK_BYTES):
        pass
