"""``edge doctor``'s table: the findings grouped by section, each fix under its finding, and the counts."""

from __future__ import annotations

import socket
from typing import Iterable

from edge.doctor.base import FAIL, OK, WARN, Check


def summary(checks: Iterable[Check]) -> dict[str, int]:
    counts = {OK: 0, WARN: 0, FAIL: 0}
    for c in checks:
        counts[c.status] += 1
    return counts


def format_report(checks: list[Check]) -> str:
    label = {OK: "ok  ", WARN: "WARN", FAIL: "FAIL"}
    width = max((len(c.name) for c in checks), default=8)
    lines = [f"edge doctor on {socket.gethostname()}"]
    section = None
    for c in checks:
        if c.section != section:
            section = c.section
            lines.append(f"\n{section}")
        lines.append(f"  {label[c.status]}  {c.name.ljust(width)}  {c.detail}")
        if c.fix and c.status != OK:
            pad = " " * (10 + width)
            for i, line in enumerate(c.fix.splitlines()):
                lines.append(f"{pad}{'fix: ' if i == 0 else '     '}{line}")
    n = summary(checks)
    lines.append(f"\n{n[OK]} ok, {n[WARN]} warnings, {n[FAIL]} failures")
    return "\n".join(lines)

