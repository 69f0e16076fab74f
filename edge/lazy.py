"""Lazy package exports: a package names its public objects and the submodule of each, and a submodule
is imported only when one of its names is first used, so importing the package pulls in no optional
library (OpenCV, python-can, gpiozero...).

Example (in a package's ``__init__.py``)::

    _EXPORTS = {"MPU6050": "edge.drivers.mpu6050"}
    __all__ = sorted(_EXPORTS)
    __getattr__ = lazy_exports(__name__, _EXPORTS)
"""

from __future__ import annotations

import importlib
from typing import Any, Callable, Mapping


def lazy_exports(package: str, exports: Mapping[str, str]) -> Callable[[str], Any]:
    """A module ``__getattr__`` (PEP 562) for ``package`` resolving ``exports[name]``, a module path, on use."""

    def __getattr__(name: str) -> Any:
        module = exports.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        return getattr(importlib.import_module(module), name)

    return __getattr__
