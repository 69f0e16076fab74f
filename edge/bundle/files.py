"""Opening the files the bundle package reads (bundles, key files): regular files only.

A path naming a FIFO would block ``open()`` forever, a device could stream without end and a directory
gives a bare OSError: each is refused by ``os.stat`` before the file is opened, then checked again with
``fstat`` on the open descriptor (opened non-blocking, so a FIFO swapped in between the two cannot hang).
"""

from __future__ import annotations

import os
import stat
from typing import BinaryIO

from edge.errors import EdgeValueError

_KINDS = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISSOCK, "a socket"),
          (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"))


def file_kind(mode: int) -> str:
    """What a ``st_mode`` is, in words: ``a regular file``, ``a directory``, ``a FIFO``..."""
    if stat.S_ISREG(mode):
        return "a regular file"
    return next((name for test, name in _KINDS if test(mode)), "a special file")


def open_regular(path: str | os.PathLike, what: str, error: type[EdgeValueError]) -> tuple[BinaryIO, int]:
    """``path`` opened for reading and its size in bytes; raises ``error`` (naming ``what``, e.g.
    ``"bundle"``) when it is missing, unreadable or not a regular file."""
    shown = os.fsdecode(path)
    try:
        _require_regular(os.stat(path).st_mode, shown, what, error)
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise error(f"{shown}: no such {what} file; expected the path of a regular file") from None
    except OSError as exc:
        raise error(f"{shown}: cannot read the {what} file ({exc.strerror}); check the path and its permissions"
                    ) from exc
    try:
        st = os.fstat(fd)
        _require_regular(st.st_mode, shown, what, error)  # replaced between stat() and open()
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb"), st.st_size
    except BaseException:
        os.close(fd)
        raise


def read_regular(path: str | os.PathLike, what: str, limit_bytes: int, error: type[EdgeValueError]) -> bytes:
    """The bytes of the regular file ``path``, refused (``error``) when over ``limit_bytes``."""
    fh, size = open_regular(path, what, error)
    with fh:
        if size > limit_bytes:
            raise error(f"{os.fsdecode(path)}: the {what} file is {size} bytes, over the {limit_bytes}-byte limit; "
                        f"is it the right file?")
        data = fh.read(limit_bytes + 1)
    if len(data) > limit_bytes:  # grew since fstat
        raise error(f"{os.fsdecode(path)}: the {what} file is over the {limit_bytes}-byte limit")
    return data


def _require_regular(mode: int, shown: str, what: str, error: type[EdgeValueError]) -> None:
    if not stat.S_ISREG(mode):
        raise error(f"{shown}: is {file_kind(mode)}, not a regular file; expected a {what} file")
