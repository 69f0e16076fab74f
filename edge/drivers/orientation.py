"""How a sensor is mounted: the rotation from its axes to the body's, from a matrix or signed axis names.

Shared by the IMU driver (:class:`edge.drivers.mpu6050.MPU6050` ``orientation=``) and its virtual
chip (``mounting=``), which applies the inverse.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from edge.errors import EdgeValueError

_AXES = {"x": 0, "y": 1, "z": 2}


def orientation_matrix(spec: Any) -> np.ndarray:
    """The 3×3 rotation that maps sensor axes onto body axes (``body = R @ sensor``).

    ``spec`` is a 3×3 array, ``None`` (identity) or three signed axis names giving, for each body
    axis, the sensor axis it reads, e.g. ``("-y", "x", "z")`` for a chip turned 90° about Z.
    """
    if spec is None:
        return np.eye(3)
    if isinstance(spec, str):
        spec = [s.strip() for s in spec.split(",")]
    if len(spec) == 3 and all(isinstance(s, str) for s in spec):
        r = np.zeros((3, 3))
        for row, name in enumerate(spec):
            sign = -1.0 if name.startswith("-") else 1.0
            axis = name.lstrip("+-").lower()
            if axis not in _AXES:
                raise EdgeValueError(f"orientation axis must be one of x, y, z with optional sign, got {name!r}")
            r[row, _AXES[axis]] = sign
    else:
        r = np.asarray(spec, dtype=float)
    proper = r.shape == (3, 3) and np.allclose(r @ r.T, np.eye(3), atol=1e-6) and np.isclose(np.linalg.det(r), 1.0)
    if not proper:
        raise EdgeValueError(f"orientation must be a proper rotation (3x3, orthonormal, det +1), got {spec!r}")
    return r
