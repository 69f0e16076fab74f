"""edge: an edge-inference runtime for Raspberry-Pi-class robots and vehicles.

The device side (``edge.runtime``, ``edge.drivers``, ``edge.control``, ``edge.apps``) needs numpy and
one inference backend only. Nothing here opens hardware or imports a backend at import time.

Example::

    import edge.runtime
    model = edge.runtime.load("models/roll_sideslip.edgebundle")
    roll_rad, sideslip_rad = model(features)[0]
"""

__version__ = "0.1.0"

from edge.errors import (  # noqa: F401  (re-exported: one place for the error roles)
    EdgeError,
    InitialisationError,
    OperationError,
    UnavailableError,
)
