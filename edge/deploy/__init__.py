"""Deploying models to a device: ``edge flash`` (atomic install, keep-N, rollback, local or over ssh)
and hot reload of the installed model inside a running app.

- :mod:`edge.deploy.target` — the install layout on the device (versions, ``current`` link, config).
- :mod:`edge.deploy.flash` — verify a bundle for a target and install it; ``edge flash``.
- :mod:`edge.deploy.remote` — the same install on a robot over the system ssh (or rsync/scp).
- :mod:`edge.deploy.reload` — :class:`ModelReloader`: load, check and swap in a new model between cycles;
  :mod:`edge.deploy.interface` (what the app needs of a model) and :mod:`edge.deploy.probe` (the parity
  self-test) are its checks.

Example::

    from edge.deploy import flash, ModelReloader
    flash("models/roll.edgebundle", "pi@robot.local")            # on the workstation
    reloader = ModelReloader("/home/pi/edge-models")             # in the app on the robot
"""

from __future__ import annotations

from typing import Any

_LAZY = {
    "Target": "edge.deploy.target", "TargetConfig": "edge.deploy.target",
    "flash": "edge.deploy.flash", "rollback": "edge.deploy.flash", "open_target": "edge.deploy.flash",
    "verify_for_target": "edge.deploy.flash",
    "ModelReloader": "edge.deploy.reload", "ModelInterface": "edge.deploy.interface",
    "probe_check": "edge.deploy.probe",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:  # submodules are imported on first use (the reloader pulls in numpy)
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'edge.deploy' has no attribute {name!r}")
