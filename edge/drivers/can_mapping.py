"""The CAN mapping and its database: which DBC signal feeds which model feature, and how to find it.

A mapping file (:class:`SignalMapping`, JSON) names, for each model input (``features``, in model
order), training target (``targets``) and published output (``outputs``), the ``"MESSAGE.Signal"`` in
the vehicle's DBC, so a user brings their own DBC and a mapping, not code. :func:`load_database`
reads the DBC with cantools; :func:`find_signal` and :func:`find_message` resolve names in it with
errors that list what the database has; :func:`clip_to_signal_range` clips a value to a signal's DBC
[minimum, maximum] before encoding (a receiver drops values outside it) and :func:`encodable_values`
checks and clips a whole frame's values, refusing what is not a finite number.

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
from typing import Any, Mapping

from edge.errors import EdgeValueError, missing_extra


@dataclass
class SignalMapping:
    """Feature name → ``"MESSAGE.Signal"`` for model inputs (``features``, in model order), training
    targets (``targets``) and published outputs (``outputs``). ``dbc`` is the DBC file the mapping was
    written for (relative to the mapping file)."""

    features: dict[str, str]
    outputs: dict[str, str] = field(default_factory=dict)
    targets: dict[str, str] = field(default_factory=dict)
    dbc: str | None = None
    stale_after_s: float | None = None

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], base_dir: str | None = None) -> "SignalMapping":
        """The mapping a parsed JSON object describes; anything else is an :class:`EdgeValueError`
        saying which key is wrong."""
        if not isinstance(data, Mapping) or not isinstance(data.get("features"), Mapping):
            raise EdgeValueError(
                "a CAN mapping must be a JSON object with a 'features' object mapping feature names to "
                f"'MESSAGE.Signal'; got {sorted(map(str, data)) if isinstance(data, Mapping) else type(data).__name__}"
            )
        sections = {}
        for section in ("features", "outputs", "targets"):
            entries = data.get(section, {})
            if not isinstance(entries, Mapping):
                raise EdgeValueError(
                    f"mapping {section!r} must be an object of name: 'MESSAGE.Signal', got {type(entries).__name__}"
                )
            for feat, sig in entries.items():
                if not isinstance(sig, str) or sig.count(".") != 1:
                    raise EdgeValueError(f"mapping {section}[{feat!r}] must be 'MESSAGE.Signal', got {sig!r}")
            sections[section] = dict(entries)
        dbc = data.get("dbc")
        if dbc is not None and not isinstance(dbc, str):
            raise EdgeValueError(f"mapping 'dbc' must be the DBC file's path, got {dbc!r}")
        if dbc and base_dir and not os.path.isabs(dbc):
            dbc = os.path.join(base_dir, dbc)
        stale_after_s = data.get("stale_after_s")
        if stale_after_s is not None and (
            isinstance(stale_after_s, bool)
            or not isinstance(stale_after_s, (int, float))
            or not 0 < stale_after_s < math.inf
        ):
            raise EdgeValueError(f"mapping 'stale_after_s' must be a number of seconds > 0, got {stale_after_s!r}")
        return cls(**sections, dbc=dbc, stale_after_s=None if stale_after_s is None else float(stale_after_s))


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


def load_database(path: str) -> Any:
    """Load a DBC (or any format cantools reads) as a ``cantools.database.Database``."""
    try:
        import cantools
    except ImportError as exc:
        raise missing_extra("cantools", "drivers", exc) from exc
    try:
        return cantools.database.load_file(path)
    except Exception as exc:  # cantools raises its own parse errors and OSError
        raise EdgeValueError(f"cannot load CAN database {path!r}: {exc}") from exc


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
