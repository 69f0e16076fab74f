"""``edge info``'s parity section: the manifest's ``parity`` record as tables, one row per artifact ×
output (× column for regression), instead of a flat dump of every key.

The record (written by ``export``'s parity check) holds, per artifact and output, either a
regression entry (``columns``: ``rmse`` / ``max_abs`` per output column, in the output's ``units``)
or a classification entry (``argmax_agreement`` with the FP32 reference, ``f1`` / ``f1_delta`` /
``accuracy`` against the labels); ``measured_on`` names the machine and kernel class the figures
were measured on (a different CPU's INT8 kernels can round differently: ``edge probe`` checks).
The rest of the record (reference, evaluation, gates, EdgeTPU report...) follows, one line per key.
A foreign manifest may hold any JSON here: what does not have the expected shape is shown flat,
never an error. ``edge info --json`` prints the raw record.

Example::

    lines = parity_lines(manifest.raw["parity"])
"""

from __future__ import annotations

import json
import math
from typing import Any

__all__ = ["parity_lines"]

_REGRESSION_HEADER = ("artifact", "output", "column", "rmse", "max_abs", "unit")
_CLASSIFICATION_HEADER = ("artifact", "output", "agreement", "F1", "F1 change", "accuracy")
#: Keys the header line and the tables show; every other key follows, one line each.
_SHOWN = ("artifacts", "measured_on", "reference", "evaluation")


def parity_lines(parity: Any) -> list[str]:
    """The parity record as indented lines: a header, the tables, then the other keys."""
    if not isinstance(parity, dict):
        return [f"  parity: {_text(parity)}"]
    lines = [_header(parity)]
    artifacts = parity.get("artifacts")
    regression, classification, other = _rows(artifacts if isinstance(artifacts, dict) else {})
    if not isinstance(artifacts, dict) and artifacts is not None:
        other.append(f"artifacts: {_text(artifacts)}")
    for header, rows in ((_REGRESSION_HEADER, regression), (_CLASSIFICATION_HEADER, classification)):
        if rows:
            lines += _table([header, *rows], indent="    ")
    lines += [f"    {line}" for line in other]
    lines += [f"    {key}: {_text(value)}" for key, value in parity.items() if key not in _SHOWN]
    return lines


def _header(parity: dict[str, Any]) -> str:
    """``parity (against REFERENCE; N samples, held back from calibration; measured on KERNEL CLASS ...)``."""
    parts = []
    if parity.get("reference"):
        parts.append(f"against {_text(parity['reference'])}")
    evaluation = parity.get("evaluation")
    if isinstance(evaluation, dict) and "samples" in evaluation:
        held = ", held back from calibration" if evaluation.get("held_back_from_calibration") is True else ""
        parts.append(f"{_text(evaluation['samples'])} evaluation samples{held}")
    elif evaluation is not None:
        parts.append(f"evaluation {_text(evaluation)}")
    measured = parity.get("measured_on")
    if isinstance(measured, dict):
        where = measured.get("kernel_class", "?")
        extra = ", ".join(f"{k} {_text(v)}" for k, v in measured.items() if k != "kernel_class")
        parts.append(f"measured on {_text(where)}" + (f" ({extra})" if extra else ""))
    elif measured is not None:
        parts.append(f"measured on {_text(measured)}")
    else:
        parts.append("kernel class not recorded (an export before parity.measured_on)")
    return "  parity" + (f" ({'; '.join(parts)})" if parts else "") + ":"


def _rows(artifacts: dict[str, Any]) -> tuple[list[tuple[str, ...]], list[tuple[str, ...]], list[str]]:
    """(regression rows, classification rows, flat lines for entries of another shape)."""
    regression: list[tuple[str, ...]] = []
    classification: list[tuple[str, ...]] = []
    other: list[str] = []
    for artifact, outputs in artifacts.items():
        if not isinstance(outputs, dict):
            other.append(f"{artifact}: {_text(outputs)}")
            continue
        for output, entry in outputs.items():
            if isinstance(entry, dict) and isinstance(entry.get("columns"), dict):
                regression += _regression_rows(str(artifact), str(output), entry)
            elif isinstance(entry, dict) and "argmax_agreement" in entry:
                classification.append((str(artifact), str(output), _percent(entry.get("argmax_agreement")),
                                       _number(entry.get("f1")), _number(entry.get("f1_delta"), signed=True),
                                       _number(entry.get("accuracy"))))
            else:
                other.append(f"{artifact} {output}: {_text(entry)}")
    return regression, classification, other


def _regression_rows(artifact: str, output: str, entry: dict[str, Any]) -> list[tuple[str, ...]]:
    units = entry.get("units") if isinstance(entry.get("units"), list) else []
    rows = []
    for i, (column, figures) in enumerate(entry["columns"].items()):
        figures = figures if isinstance(figures, dict) else {}
        unit = units[i] if i < len(units) else (units[0] if len(units) == 1 else "-")
        rows.append((artifact, output, str(column), _number(figures.get("rmse")), _number(figures.get("max_abs")),
                     _text(unit)))
    return rows


def _table(rows: list[tuple[str, ...]], indent: str) -> list[str]:
    """Left-aligned columns, two spaces apart, with a rule under the header."""
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    lines = [indent + "  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)).rstrip() for row in rows]
    lines.insert(1, indent + "  ".join("-" * w for w in widths))
    return lines


def _number(value: Any, signed: bool = False) -> str:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return "-" if value is None else _text(value)
    if not math.isfinite(value):
        return str(value)
    return f"{value:+.4g}" if signed else f"{value:.4g}"


def _percent(value: Any) -> str:
    if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
        return f"{100 * value:.2f}%"
    return _number(value)


def _text(value: Any) -> str:
    """One line of any JSON value: dicts as ``key value, ...``, floats to 6 significant digits."""
    if isinstance(value, dict):
        return ", ".join(f"{k} {_text(v)}" for k, v in value.items()) if value else "-"
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, list):
        return json.dumps(value, default=str)
    return str(value)
