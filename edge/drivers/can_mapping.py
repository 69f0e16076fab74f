"""The CAN mapping and its database: which DBC signal feeds which model feature, and how to find it.

A mapping file (:class:`SignalMapping`, JSON) names, for each model input (``features``, in model
order), training target (``targets``) and published output (``outputs``), the ``"MESSAGE.Signal"`` in
the vehicle's DBC, so a user brings their own DBC and a mapping, not code. :func:`load_database`
reads the DBC with cantools; :func:`find_signal` and :func:`find_message` resolve names in it with
errors that list what the database has; :func:`clip_to_signal_range` clips a value to a signal's DBC
[minimum, maximum] before encoding (a receiver drops values outside it) and :func:`encodable_values`
checks and clips a whole frame's values, refusing what is not a finite number.

An entry may also be an object with a unit, a sign bit, scale/offset and invert
(:mod:`edge.drivers.can_units`); ``"dbc"`` may list several files (a car's DBC plus one for an added
sensor), loaded into one database; ``"strict": false`` loads them without cantools' strict checks
(:func:`strict_problems` lists what that skipped, :data:`LOAD_FAILURES` explains each kind of failure).

Multiplexed messages: a signal of a multiplexed message is named like any other (``"MESSAGE.Signal"``;
DBC signal names are unique within a message). It is carried only by the frames whose multiplexer
value lists it (:func:`carried_signals`), so it arrives once per rotation through the multiplexer's
values (:func:`pages_per_rotation`).

The live side (draining the bus, the latest-value table, sending) is :mod:`edge.drivers.can_source`;
the virtual ECU of the HIL (``hil_sim.devices.can_node``) encodes with the same helpers.

Example::

    db = load_database("vehicles.dbc")
    mapping = load_mapping("van.mapping.json")
    message, signal = find_signal(db, "VAN_ESTIMATE.RollAngle")
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

from edge.drivers.can_units import SignalEntry, parse_entry
from edge.errors import EdgeValueError, import_optional

#: The sections of a mapping, each name → entry.
SECTIONS = ("features", "outputs", "targets")


@dataclass
class SignalMapping:
    """Feature name → ``"MESSAGE.Signal"`` for model inputs (``features``, in model order), training
    targets (``targets``) and published outputs (``outputs``); ``entries`` holds, per section, each
    name's :class:`~edge.drivers.can_units.SignalEntry` (unit, sign bit, scale/offset, invert; made
    from the plain names when not given). ``dbc`` is the DBC file the mapping was written for
    (relative to the mapping file), or a list of them loaded into one database (a car's DBC plus one
    for an added sensor and the estimates). ``strict``: load it with cantools' strict checks."""

    features: dict[str, str]
    outputs: dict[str, str] = field(default_factory=dict)
    targets: dict[str, str] = field(default_factory=dict)
    dbc: str | list[str] | None = None
    stale_after_s: float | None = None
    strict: bool = True
    entries: dict[str, dict[str, SignalEntry]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for section in SECTIONS:
            given = self.entries.setdefault(section, {})
            for name, qualified in getattr(self, section).items():
                if name not in given or given[name].signal != qualified:
                    given[name] = SignalEntry(name, qualified)

    def entry(self, section: str, name: str) -> SignalEntry:
        """The entry of ``name`` in ``section`` (``"features"``, ``"outputs"`` or ``"targets"``)."""
        return self.entries[section][name]

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], base_dir: str | None = None) -> "SignalMapping":
        """The mapping a parsed JSON object describes; anything else is an :class:`EdgeValueError`
        saying which key is wrong."""
        if not isinstance(data, Mapping) or not isinstance(data.get("features"), Mapping):
            raise EdgeValueError(
                "a CAN mapping must be a JSON object with a 'features' object mapping feature names to "
                f"'MESSAGE.Signal'; got {sorted(map(str, data)) if isinstance(data, Mapping) else type(data).__name__}"
            )
        sections, entries = {}, {}
        for section in SECTIONS:
            given = data.get(section, {})
            if not isinstance(given, Mapping):
                raise EdgeValueError(
                    f"mapping {section!r} must be an object of name: 'MESSAGE.Signal', got {type(given).__name__}"
                )
            entries[section] = {name: parse_entry(section, name, entry) for name, entry in given.items()}
            sections[section] = {name: e.signal for name, e in entries[section].items()}
        dbc = data.get("dbc")
        files = [dbc] if isinstance(dbc, str) else dbc
        if dbc is not None and (not isinstance(files, list) or not files or not all(isinstance(f, str) for f in files)):
            raise EdgeValueError(f"mapping 'dbc' must be the DBC file's path or a list of paths, got {dbc!r}")
        if files and base_dir:
            files = [f if os.path.isabs(f) else os.path.join(base_dir, f) for f in files]
        if files:
            dbc = files[0] if isinstance(dbc, str) else files
        stale_after_s = data.get("stale_after_s")
        if stale_after_s is not None and (
            isinstance(stale_after_s, bool)
            or not isinstance(stale_after_s, (int, float))
            or not 0 < stale_after_s < math.inf
        ):
            raise EdgeValueError(f"mapping 'stale_after_s' must be a number of seconds > 0, got {stale_after_s!r}")
        strict = data.get("strict", True)
        if not isinstance(strict, bool):
            raise EdgeValueError(f"mapping 'strict' must be true or false (cantools' strict DBC checks), got {strict!r}")
        return cls(**sections, dbc=dbc, stale_after_s=None if stale_after_s is None else float(stale_after_s),
                   strict=strict, entries=entries)


def load_mapping(path: str) -> SignalMapping:
    """Read a mapping JSON file (see :class:`SignalMapping`)."""
    try:
        with open(path, encoding="utf-8") as fh:
            data = json.load(fh)
    except (OSError, ValueError, RecursionError) as exc:  # ValueError: bad JSON or not UTF-8
        raise EdgeValueError(
            f"cannot read CAN mapping {path!r}: {type(exc).__name__}: {str(exc)[:200]}; "
            "expected a UTF-8 JSON file with 'features'"
        ) from exc
    return SignalMapping.from_dict(data, base_dir=os.path.dirname(os.path.abspath(path)))


def load_database(path: str | os.PathLike | Sequence[str | os.PathLike], strict: bool = True) -> Any:
    """Load a DBC (or any format cantools reads) as a ``cantools.database.Database``; a list of files
    is loaded into one database (their frame ids and message names must not collide). ``strict``:
    cantools' checks that signals neither overlap nor overrun their message; ``strict=False`` skips
    them (:func:`strict_problems` lists what was skipped). A failure is an :class:`EdgeValueError`
    saying what kind it is and what to do (:func:`explain_load_failure`)."""
    cantools = import_optional("cantools", "cantools", "drivers")
    paths = [path] if isinstance(path, (str, os.PathLike)) else list(path)
    if not paths:
        raise EdgeValueError("load_database needs at least one DBC file, got an empty list")
    db = None
    for one in paths:
        try:
            loaded = cantools.database.load_file(one, strict=strict)
        except Exception as exc:  # cantools raises its own parse errors, ValueError and OSError
            raise EdgeValueError(explain_load_failure(str(one), exc, strict)) from exc
        db = loaded if db is None else _merge(db, loaded, str(one))
    return db


def _merge(db: Any, more: Any, path: str) -> Any:
    names = {m.name for m in db.messages}
    ids = {(m.frame_id, m.is_extended_frame): m.name for m in db.messages}
    for message in more.messages:
        clash = ids.get((message.frame_id, message.is_extended_frame))
        if message.name in names or clash:
            raise EdgeValueError(
                f"DBC {path!r}: message {message.name} (id 0x{message.frame_id:x}) collides with "
                f"{message.name if message.name in names else clash} of the files before it; expected distinct "
                "names and ids. Rename or renumber it in the added file")
        db.messages.append(message)
    db.nodes.extend(n for n in more.nodes if n.name not in {k.name for k in db.nodes})
    db.refresh()
    return db


#: Kinds of DBC load failure: (what cantools' message contains, what it means and what to do).
LOAD_FAILURES: tuple[tuple[str, str], ...] = (
    ("are overlapping", "two signals share bits (often alternatives the DBC does not mark as multiplexed). "
     "If the signals you map are not among them, load it non-strictly: \"strict\": false in the mapping, "
     "--no-strict on the command line, load_database(path, strict=False)"),
    ("does not fit in message", "a signal runs past its message's length. If you do not map it, load it "
     "non-strictly (\"strict\": false, --no-strict), or fix its start bit or the message's length in the DBC"),
    ("more than 11 bits", "an extended (29-bit) frame id written without its flag: in a DBC an extended id "
     "carries bit 31 (BO_ 2147483648 + the id). Add 0x80000000 to that BO_ id in the DBC; non-strict "
     "loading does not skip this"),
    ("more than 29 bits", "a frame id is larger than CAN allows (29 bits): fix that BO_ id in the DBC"),
    ("unused VAL_", "the DBC has value tables (VAL_) for signals it does not define: delete those VAL_ lines "
     "or define the signals; non-strict loading does not skip this"),
    ("Invalid syntax", "the file is not valid DBC at the line shown (e.g. a name starting with a digit, or a "
     "CM_ comment without its object type): fix that line; non-strict loading does not skip this"),
)


def explain_load_failure(path: str, exc: BaseException, strict: bool = True) -> str:
    """The message for a DBC ``path`` cantools could not load: what it said, what kind of failure that
    is (:data:`LOAD_FAILURES`) and what to do."""
    said = " ".join(str(exc).split())[:300]
    for marker, advice in LOAD_FAILURES:
        if marker in said:
            if not strict and "non-strictly" in advice:
                advice = advice.split(". If")[0] + ": fix it in the DBC (this was already a non-strict load)"
            return f"cannot load CAN database {path!r}: {said}; {advice}"
    if isinstance(exc, OSError):
        return f"cannot load CAN database {path!r}: {said}; expected a readable DBC file: check the path"
    return (f"cannot load CAN database {path!r}: {type(exc).__name__}: {said}; expected a file cantools reads "
            "(DBC, KCD, SYM, ARXML): check its format")


def strict_problems(db: Any) -> list[str]:
    """What cantools' strict checks say about each message of ``db`` (empty for a database that loads
    strictly): after a non-strict load, the list of what was ignored."""
    problems = []
    for message in db.messages:
        try:
            message.refresh(strict=True)
        except Exception as exc:  # cantools.database.errors.Error
            problems.append(f"{message.name}: {exc}")
            message.refresh(strict=False)
    return problems


def find_message(db: Any, name: str) -> Any:
    """The database's message ``name`` (a ``cantools`` Message); the error lists the messages it has."""
    try:
        return db.get_message_by_name(name)
    except KeyError:
        raise EdgeValueError(
            f"no message {name!r} in the CAN database; it has {', '.join(m.name for m in db.messages)}"
        ) from None


def find_signal(db: Any, qualified: str) -> tuple[Any, Any]:
    """``(message, signal)`` for a ``"MESSAGE.Signal"`` name; the error lists what the database has."""
    msg_name, _, sig_name = qualified.partition(".")
    try:
        message = db.get_message_by_name(msg_name)
    except KeyError:
        raise EdgeValueError(
            f"CAN signal {qualified!r}: no message {msg_name!r} in the database; it has "
            f"{', '.join(m.name for m in db.messages)}"
        ) from None
    for signal in message.signals:
        if signal.name == sig_name:
            return message, signal
    raise EdgeValueError(
        f"CAN signal {qualified!r}: message {msg_name} has no signal {sig_name!r}; it has "
        f"{', '.join(s.name for s in message.signals)}"
    )


def clip_to_signal_range(signal: Any, value: float) -> float:
    """``value`` clipped to the signal's DBC [minimum, maximum] (either may be absent)."""
    if signal.minimum is not None:
        value = max(value, float(signal.minimum))
    if signal.maximum is not None:
        value = min(value, float(signal.maximum))
    return value


def carried_signals(message: Any, values: Mapping[str, Any]) -> list[Any]:
    """The signals a frame of ``message`` carries when its multiplexers take the values in ``values``:
    all of them for a plain message; for a multiplexed one, those outside any multiplexer and those
    whose multiplexer's value lists them (nested multiplexers follow the same rule)."""
    by_name = {s.name: s for s in message.signals}

    def carried(signal: Any) -> bool:
        if signal.multiplexer_signal is None:
            return True
        mux = by_name[signal.multiplexer_signal]
        return carried(mux) and _multiplexer_value(message, mux.name, values) in signal.multiplexer_ids

    return [s for s in message.signals if carried(s)]


def encodable_values(message: Any, values: Mapping[str, Any]) -> dict[str, float]:
    """The values of the signals a frame of ``message`` carries (:func:`carried_signals`), each a
    finite number clipped to its DBC range. A missing signal, or a value that is not a finite number
    (NaN, ±inf, a string, None), is refused with an :class:`EdgeValueError` naming the signal and the
    value: nothing is sent rather than a number the sender did not mean."""
    out = {}
    for signal in carried_signals(message, values):
        if signal.name not in values:
            raise EdgeValueError(
                f"message {message.name} needs signal {signal.name}; got {', '.join(values) or 'no signals'}"
            )
        number = _finite_number(values[signal.name])
        if number is None:
            raise EdgeValueError(
                f"CAN signal {message.name}.{signal.name} must be a finite number, got {values[signal.name]!r}; "
                "nothing was sent (send a value in the DBC range, or stop sending until there is one)"
            )
        out[signal.name] = clip_to_signal_range(signal, number)
    return out


def _finite_number(value: Any) -> float | None:
    if isinstance(value, (str, bytes)):  # float("1.5") would take a string: a signal's value is a number
        return None
    try:
        number = float(value)
    except (TypeError, ValueError, OverflowError):
        return None
    return number if math.isfinite(number) else None


def pages_per_rotation(message: Any, signal: Any) -> int:
    """How many frames of ``message`` a sender rotating through its multiplexer's values sends per
    frame that carries ``signal`` (1 for a signal outside any multiplexer)."""
    if signal.multiplexer_signal is None:
        return 1
    return max(1, len(_mux_values(message, signal.multiplexer_signal)))


def _multiplexer_value(message: Any, mux_name: str, values: Mapping[str, Any]) -> int:
    """The multiplexer's value in ``values``: one the DBC defines, or an :class:`EdgeValueError` (a
    frame with another would carry none of the pages, and clipping it could pick a page unasked)."""
    defined = sorted(_mux_values(message, mux_name))
    value = values.get(mux_name)
    number = _finite_number(value)
    if number is None or number not in defined:
        raise EdgeValueError(
            f"message {message.name} is multiplexed: its multiplexer {mux_name} must be one of {defined} "
            f"(it says which signals the frame carries), got {'no value' if mux_name not in values else repr(value)}"
        )
    return int(number)


def _mux_values(message: Any, mux_name: str) -> set[int]:
    return {i for s in message.signals if s.multiplexer_signal == mux_name for i in (s.multiplexer_ids or ())}
