"""The CAN mapping checked against a DBC and a model: what ``edge can check`` prints and the apps run at start-up.

:func:`check_mapping` resolves every entry of a :class:`~edge.drivers.can_mapping.SignalMapping`
against a cantools database and the model's units and rate: the signal exists, its unit converts to
the bundle's (:mod:`edge.drivers.can_units`), its sign bit is a 1-bit signal of the same message
carried whenever the magnitude is, a multiplexed signal's pages, and its message's cycle time
against the model's period and the stale threshold that follows. The result (:class:`MappingCheck`)
has one :class:`CheckRow` per entry (the conversion table), the errors (the app cannot run: it
raises them together) and the warnings (it runs, but the user should know), and, for a database
loaded non-strictly, what cantools' strict checks would have refused.

Example::

    check = check_mapping(load_mapping("van.mapping.json"), db, units=manifest_units(model), rate_hz=50)
    print("\\n".join(check.lines())); check.raise_for_errors()
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any, Mapping

from edge.drivers.can_mapping import SECTIONS, SignalMapping, find_signal, pages_per_rotation, strict_problems
from edge.drivers.can_units import SignalEntry, manifest_units, resolve_entry
from edge.errors import EdgeValueError

log = logging.getLogger("edge.drivers")

#: A signal is stale after this many of its update periods when nothing else says (CanSource's default).
STALE_CYCLES = 3.0
#: ...and after this long without a cycle time in the DBC.
STALE_WITHOUT_CYCLE_S = 0.1


@dataclass
class CheckRow:
    """One entry: ``section``/``name``, the resolved ``entry`` (None when it did not resolve), the
    message's id and kind, the signal's DBC unit and range, ``update_s`` (the DBC cycle time times the
    multiplexer's pages; None without one), ``stale_s``, ``mux`` (how it is multiplexed, "" if not)
    and ``problems`` (errors) / ``notes`` (warnings) about it."""

    section: str
    name: str
    signal: str
    entry: SignalEntry | None = None
    frame: str = ""
    dbc_unit: str = ""
    dbc_range: tuple[float, float] = (-math.inf, math.inf)
    update_s: float | None = None
    stale_s: float | None = None
    mux: str = ""
    problems: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


@dataclass
class MappingCheck:
    """What :func:`check_mapping` found: ``rows`` (the conversion table), ``errors``, ``warnings`` and
    ``ignored`` (what a non-strict load skipped)."""

    rows: list[CheckRow]
    rate_hz: float | None
    ignored: list[str] = field(default_factory=list)

    @property
    def errors(self) -> list[str]:
        return [f"{r.section}[{r.name!r}] {r.signal}: {p}" for r in self.rows for p in r.problems]

    @property
    def warnings(self) -> list[str]:
        return [f"{r.section}[{r.name!r}] {r.signal}: {n}" for r in self.rows for n in r.notes]

    def entries(self, section: str) -> dict[str, SignalEntry]:
        """The resolved entries of ``section`` (name → entry), those that resolved."""
        return {r.name: r.entry for r in self.rows if r.section == section and r.entry is not None}

    def raise_for_errors(self) -> None:
        """An :class:`EdgeValueError` listing every error, if there is one."""
        if self.errors:
            raise EdgeValueError(f"the CAN mapping does not fit the DBC and the model ({len(self.errors)} "
                                 "problems; `edge can check MAPPING --bundle B` prints the table):\n  "
                                 + "\n  ".join(self.errors))

    def lines(self) -> list[str]:
        """The conversion table, then the errors, the warnings and what a non-strict load ignored."""
        out = [f"{'entry':30s} {'signal':44s} {'frame':16s} {'DBC unit':>10s} -> {'model unit':10s} "
               f"{'gain':>12s} {'bias':>9s}  sign  {'update':>8s} {'stale':>7s}  mux"]
        for r in self.rows:
            e = r.entry
            conv = (f"{e.from_unit or '-':>10s} -> {e.to_unit or '(none)':10s} {e.gain:12.6g} {e.bias:9.4g}" if e
                    else f"{r.dbc_unit or '-':>10s} -> {'?':10s} {'?':>12s} {'?':>9s}")
            sign = (f"{e.sign}={e.negative_when}" if e is not None and e.sign else "-")
            out.append(f"{r.section[:-1] + ' ' + r.name:30s} {r.signal:44s} {r.frame:16s} {conv}  {sign:4s}  "
                       f"{_ms(r.update_s):>8s} {_ms(r.stale_s):>7s}  {r.mux or '-'}")
        out += [f"error: {e}" for e in self.errors] + [f"warning: {w}" for w in self.warnings]
        if self.ignored:
            out.append(f"non-strict load ignored {len(self.ignored)} problems of the DBC:")
            out += [f"  {p}" for p in self.ignored]
        out.append(f"{len(self.rows)} entries, {len(self.errors)} errors, {len(self.warnings)} warnings"
                   + (f"; model rate {self.rate_hz:g} Hz" if self.rate_hz else "; no model rate (pass --bundle)"))
        return out


def _ms(seconds: float | None) -> str:
    return "-" if seconds is None else f"{seconds * 1000:.0f} ms"


def check_mapping(mapping: SignalMapping, db: Any, *, units: Mapping[str, str] | None = None,
                  rate_hz: float | None = None, stale_after_s: float | None = None,
                  stale_cycles: float = STALE_CYCLES) -> MappingCheck:
    """Check every entry of ``mapping`` against ``db`` (see the module docstring). ``units``: name →
    the model's unit (:func:`~edge.drivers.can_units.manifest_units`; None or a missing name: no
    conversion); ``rate_hz`` the model's rate; ``stale_after_s`` the app's stale threshold (default:
    the mapping's, else ``stale_cycles`` update periods)."""
    units = dict(units or {})
    limit = stale_after_s if stale_after_s is not None else mapping.stale_after_s
    rows = []
    for section in SECTIONS:
        for name, entry in mapping.entries[section].items():
            row = CheckRow(section, name, entry.signal)
            _check_entry(row, entry, db, units.get(name))
            if section != "outputs" and row.entry is not None:
                _check_timing(row, limit, stale_cycles, rate_hz)
            rows.append(row)
    return MappingCheck(rows, rate_hz, ignored=strict_problems(db))


def _check_entry(row: CheckRow, entry: SignalEntry, db: Any, target_unit: str | None) -> None:
    try:
        message, signal = find_signal(db, entry.signal)
    except EdgeValueError as exc:
        row.problems.append(str(exc).split(": ", 1)[-1])
        return
    row.frame = (f"0x{message.frame_id:x}" + (" ext" if message.is_extended_frame else "")
                 + (" FD" if message.is_fd else ""))
    row.dbc_unit = signal.unit or ""
    row.dbc_range = (-math.inf if signal.minimum is None else float(signal.minimum),
                     math.inf if signal.maximum is None else float(signal.maximum))
    if message.cycle_time:
        row.update_s = message.cycle_time / 1000.0 * pages_per_rotation(message, signal)
    if signal.multiplexer_signal is not None:
        row.mux = f"{signal.multiplexer_signal} in {list(signal.multiplexer_ids or ())}"
    try:
        row.entry = resolve_entry(entry, row.section, signal.unit, target_unit)
    except EdgeValueError as exc:
        row.problems.append(str(exc).split(f"{entry.signal} ", 1)[-1])
        return
    if target_unit is None and (row.section != "outputs" or (signal.unit or "").strip()):
        row.notes.append(f"the model names no unit for {entry.name!r}: the value goes as it is in "
                         f"{row.entry.from_unit or 'no unit'!r} (bundles record units per feature)")
    if entry.sign is not None:
        _check_sign(row, entry, message, signal)


def _check_sign(row: CheckRow, entry: SignalEntry, message: Any, signal: Any) -> None:
    sign = next((s for s in message.signals if s.name == entry.sign), None)
    if sign is None:
        row.problems.append(f"sign bit {entry.sign!r} is not a signal of {message.name}; it has "
                            f"{', '.join(s.name for s in message.signals)}")
        return
    if sign.length != 1:
        row.problems.append(f"sign bit {sign.name} is {sign.length} bits long, expected 1: name the sign bit")
    if signal.is_signed:
        row.notes.append(f"the magnitude is a signed signal and {sign.name} flips it again: check the DBC")
    if sign.multiplexer_signal is not None and (sign.multiplexer_signal != signal.multiplexer_signal or not set(
            signal.multiplexer_ids or ()) <= set(sign.multiplexer_ids or ())):
        row.problems.append(f"sign bit {sign.name} is not carried by every frame that carries {signal.name} "
                            f"({sign.multiplexer_signal} in {list(sign.multiplexer_ids or ())}): name one that is")


def _check_timing(row: CheckRow, limit_s: float | None, stale_cycles: float, rate_hz: float | None) -> None:
    message_name, update_s = row.entry.message_name, row.update_s
    if update_s is None:
        row.stale_s = limit_s if limit_s is not None else STALE_WITHOUT_CYCLE_S
        row.notes.append(f"{message_name} has no cycle time in the DBC (GenMsgCycleTime): its rate is not "
                         f"checked; stale after {row.stale_s * 1000:.0f} ms")
        return
    row.stale_s = limit_s if limit_s is not None else stale_cycles * update_s
    if update_s >= row.stale_s:
        row.problems.append(f"updates every {update_s * 1000:.0f} ms but is stale after {row.stale_s * 1000:.0f} ms: "
                            "every cycle between two frames would be invalid. Raise \"stale_after_s\" in the "
                            f"mapping above {update_s:.3g} s, or have the ECU send it faster")
    if rate_hz and update_s > 1.0 / rate_hz * (1 + 1e-9):
        row.notes.append(f"updates every {update_s * 1000:.0f} ms, slower than the model's {1000 / rate_hz:.0f} ms "
                         f"period: the model sees each value about {update_s * rate_hz:.1f} times")


def start_up_check(mapping: Any, db: Any, model: Any, rate_hz: float, stale_after_s: float) -> dict[str, str]:
    """The app's start-up check of the mapping against the DBC and the model (what ``edge can check``
    prints: :func:`~edge.drivers.can_check.check_mapping`): raises its errors, logs its warnings and
    what a non-strict load ignored; returns the model's units (name → unit) the source converts to."""
    units = manifest_units(model)
    check = check_mapping(mapping, db, units=units, rate_hz=rate_hz, stale_after_s=stale_after_s)
    check.raise_for_errors()
    for warning in check.warnings:
        log.warning("CAN mapping: %s", warning)
    if check.ignored:
        log.warning("CAN database loaded non-strictly; it ignored: %s", "; ".join(check.ignored))
    return units
