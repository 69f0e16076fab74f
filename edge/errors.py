"""The error roles of edge, each also a fitting builtin so callers can catch either.

Every message says what was expected, what came, and what to do. Roles (as in python-can's
``CanInterfaceNotImplementedError`` / ``CanInitializationError`` / ``CanOperationError``):

- :class:`UnavailableError` — a backend, library or device is not present (an ``ImportError``).
- :class:`InitialisationError` — present, but could not be set up (an ``OSError``).
- :class:`OperationError` — set up, but an operation failed (an ``OSError``).
- :class:`AccessDeniedError` — present, but this user may not open it (a ``PermissionError``).

Value errors (bad bundle, bad input) are ``ValueError``; deadline errors are ``TimeoutError``.
"""

from __future__ import annotations

from typing import Any


class EdgeError(Exception):
    """Base of every error raised by edge."""


class UnavailableError(EdgeError, ImportError):
    """A backend, optional dependency or device is not available. The message names the extra to install."""


class InitialisationError(EdgeError, OSError):
    """A backend or device is present but failed to initialise (wrong chip, delegate load failure...)."""


class OperationError(EdgeError, OSError):
    """An operation on an initialised backend or device failed (bus error, invoke failure...)."""


class AccessDeniedError(InitialisationError, PermissionError):
    """A device or shared-memory segment exists but this user may not open it; the message names its
    owner and what to do (run as that user, join the group, fix the mode)."""


class EdgeValueError(EdgeError, ValueError):
    """A value is wrong: its message says what was expected and what came."""


class InputError(EdgeValueError):
    """An inference input has the wrong name, shape, dtype or contains non-finite values."""


class BundleError(EdgeValueError):
    """A bundle is malformed: unreadable archive, unsafe member, schema violation."""


class IntegrityError(BundleError):
    """A bundle artifact does not match the size or sha256 its manifest records."""


class SignatureError(BundleError):
    """A bundle is unsigned where a signature is required, or its signature does not verify."""


class EdgeTimeoutError(EdgeError, TimeoutError):
    """A deadline passed: no sensor sample, frame or message arrived in time."""


def missing_extra(what: str, extra: str, cause: BaseException | None = None) -> UnavailableError:
    """Build the error for an optional dependency that is not installed, naming the pip extra."""
    err = UnavailableError(
        f"{what} is not installed; install it with: pip install 'edge-robotics[{extra}]'"
        + (f" (import failed: {cause})" if cause else "")
    )
    if cause is not None:
        err.__cause__ = cause
    return err


def import_optional(module: str, what: str, extra: str) -> Any:
    """``module`` imported, or the :func:`missing_extra` error naming ``what`` and the pip extra that
    installs it: the one way edge imports a library it does not require."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise missing_extra(what, extra, exc) from exc
