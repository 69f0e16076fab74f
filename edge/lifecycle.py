"""Closing resources: a context manager that closes, and several resources on an exit path, none of
which may stop the others from closing.

Every resource in edge (a model, a driver, a slot, a reloader) has ``close()``, safe to call twice;
:class:`Closing` makes it a context manager that calls it on exit, written once.

A driver releasing its pins, or an app releasing its devices, must close every one of them even when
one fails (a pin whose factory is already gone, a bus that errors): the motors' safe state and the
other pins' release matter more than a clean close of the first. :func:`close_quietly` is that loop,
written once.

Example::

    pins, self._pins = self._pins, ()      # resources set to None first: close() stays safe twice
    close_quietly(*pins)
"""

from __future__ import annotations

import logging
from typing import Any, TypeVar

__all__ = ["Closing", "close_quietly"]

log = logging.getLogger("edge.lifecycle")

_Self = TypeVar("_Self", bound="Closing")


class Closing:
    """Mixin for a resource with ``close()``: ``with resource: ...`` closes it on the way out, exception
    or not (the exception still propagates)."""

    def __enter__(self: _Self) -> _Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def close_quietly(*closeables: Any) -> list[Exception]:
    """Call ``close()`` on each of ``closeables`` that is not None, in order, going on past any that
    raises an ``Exception``. Returns the exceptions caught (empty when all closed), each logged at debug
    level: an exit path has nothing better to do with them. Ctrl-C and ``SystemExit`` are not caught."""
    failures: list[Exception] = []
    for closeable in closeables:
        if closeable is None:
            continue
        try:
            closeable.close()
        except Exception as exc:
            failures.append(exc)
            log.debug("closing %r failed: %r", closeable, exc)
    return failures
