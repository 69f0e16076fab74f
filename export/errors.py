"""Errors of the export pipeline, each under one of edge's roles (see :mod:`edge.errors`).

- :class:`SpecError` — the model spec is wrong (dynamic shape, bad name, unknown layout).
- :class:`CalibrationError` — the calibration/evaluation data is wrong (shape, NaN, too few samples).
- :class:`TraceError` — the module cannot be traced/exported to ONNX.
- :class:`StageError` — a converter stage crashed; names the stage and keeps its log.
- :class:`ParityGateError` — an artifact missed a parity gate; lists each miss and what to try.

A missing converter dependency is :func:`edge.errors.missing_extra` naming the ``export`` extra.
"""

from __future__ import annotations

from pathlib import Path

from edge.errors import EdgeValueError, OperationError


class SpecError(EdgeValueError):
    """The export spec (inputs, outputs, layouts, gates) is not exportable as given."""


class CalibrationError(EdgeValueError):
    """Calibration or evaluation samples have the wrong shape, non-finite values or are too few."""


class TraceError(EdgeValueError):
    """torch could not trace the module to a static ONNX graph."""


class StageError(OperationError):
    """A conversion stage failed. ``stage`` names it; ``log_path`` is the kept log (or None)."""

    def __init__(self, stage: str, message: str, log_path: Path | None = None) -> None:
        self.stage = stage
        self.log_path = Path(log_path) if log_path is not None else None
        where = f" (log kept at {self.log_path})" if self.log_path is not None else ""
        super().__init__(f"stage {stage!r} failed: {message}{where}")


class ParityGateError(EdgeValueError):
    """One or more artifacts missed a parity gate; ``failures`` lists dicts describing each miss."""

    def __init__(self, failures: list[dict], hint: str) -> None:
        self.failures = failures
        self.hint = hint
        lines = [f["message"] for f in failures]
        super().__init__(
            "parity gate failed, no bundle written:\n  " + "\n  ".join(lines) + "\n" + hint
        )
