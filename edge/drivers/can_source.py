"""CAN signals in and estimates out: a ``can.BusABC`` plus a ``cantools`` database.

:class:`CanSource` drains the bus, decodes the configured signals into a latest-value table (value and
receive time per signal; stale when its frame stops arriving), sends and periodically sends frames
defined in the DBC (the estimators publish this way), and reports bus errors and bus-off. A mapping
file (:class:`~edge.drivers.can_mapping.SignalMapping`, in :mod:`edge.drivers.can_mapping` with the
DBC loading) maps DBC signal names to the feature names a model expects, so a user brings their own
vehicle's DBC and a JSON file, not code.

Timestamps are the injected clock's time at the :meth:`CanSource.poll` that decoded the frame (a poll
each control period bounds the error by that period), so one clock ages CAN values, IMU samples and
camera frames alike.

A signal of a multiplexed DBC message is updated only by the frames whose multiplexer value carries
it. A :meth:`CanSource.poll` is bounded by frames and by time (``max_poll_s`` of the source's clock,
2 ms by default), so a backlog drains over several control periods instead of overrunning one. Sending
clips values to the DBC range and refuses one that is not a finite number (nothing is sent).

Units: the table holds the model's values: each mapping entry's unit conversion, scale, offset and
sign bit (:mod:`edge.drivers.can_units`, resolved once against ``units``, the model's) is one
multiply-add per decoded signal; publishing runs it backwards. Extended ids and CAN FD frames are
decoded and sent as the DBC says.

Robustness: unknown ids are dropped with one dict miss; a frame whose length differs from the DBC's
is counted (``bad_dlc``) and dropped; a decoded value outside the DBC's [min, max] is counted
(``out_of_range``) and dropped; error frames are counted, and bus-off (CAN_ERR_BUSOFF, or failing
sends) holds transmissions until the bus restarts (CAN_ERR_RESTARTED, a data frame, a successful
probe, or an optional ``restart`` callback).

Wiring (Pi + MCP2515 HAT): ``dtoverlay=mcp2515-can0,oscillator=16000000,interrupt=25`` in ``config.txt``,
then ``ip link set can0 up type can bitrate 500000 restart-ms 100``.

Example::

    src = CanSource(can.Bus(interface="socketcan", channel="can0"), load_database("vehicles.dbc"), "van.mapping.json")
    src.poll(); x, stale = src.features()                        # model inputs in mapping order
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Mapping

import numpy as np

from edge.clock import Clock, MonotonicClock
from edge.drivers.can_mapping import (
    SignalMapping,
    encodable_values,
    find_message,
    find_signal,
    load_mapping,
    pages_per_rotation,
)
from edge.drivers.can_mapping import load_database as load_database  # "X as X": re-exported, callers import it here
from edge.drivers.can_units import SignalEntry, resolve_mapping
from edge.errors import EdgeValueError, InitialisationError, OperationError, UnavailableError, import_optional
from edge.lifecycle import Closing

# linux/can/error.h: error classes carried in an error frame's id.
CAN_ERR_BUSOFF = 0x00000040
CAN_ERR_RESTARTED = 0x00000100
_EXTENDED_KEY = 0x80000000


def open_can_bus(interface: str = "socketcan", channel: str = "can0", **kwargs: Any) -> Any:
    """``can.Bus(interface=..., channel=...)`` with the failure explained (the device-side factory).
    ``interface="edge_sim"`` gives the HIL's cross-process virtual bus once hil_sim is installed."""
    can = import_optional("can", "python-can", "drivers")
    try:
        return can.Bus(interface=interface, channel=channel, **kwargs)
    except (can.CanInterfaceNotImplementedError, ImportError) as exc:
        raise UnavailableError(f"CAN interface {interface!r} is not available ({exc}); for SocketCAN install "
                               "python-can, for edge_sim install this package with its sim extra") from exc
    except (can.CanInitializationError, OSError) as exc:
        raise InitialisationError(f"cannot open CAN {interface}:{channel} ({exc}); for SocketCAN bring the link up: "
                                  f"`sudo ip link set {channel} up type can bitrate 500000 restart-ms 100`") from exc


@dataclass
class SignalValue:
    """The latest value of one signal: ``value`` (model units, NaN before the first frame), ``t_s``
    (receive time on the source's clock), ``age_s`` and ``stale`` (older than its limit)."""

    value: float
    t_s: float
    age_s: float
    stale: bool


@dataclass
class CanStats:
    """Counters since construction. ``unknown_id`` counts frames whose id carries no tracked signal
    (dropped after one dict miss); ``deferred_polls`` the polls that stopped at their time budget or
    frame cap (frames may still wait on the bus for the next); ``refused_sends`` the periodic frames
    not sent because a value was not a finite number."""

    frames: int = 0
    decoded: int = 0
    unknown_id: int = 0
    bad_dlc: int = 0
    out_of_range: int = 0
    decode_errors: int = 0
    error_frames: int = 0
    bus_errors: int = 0
    sent: int = 0
    send_errors: int = 0
    held_sends: int = 0
    refused_sends: int = 0
    deferred_polls: int = 0
    bus_off_events: int = 0
    recoveries: int = 0


class PeriodicSend:
    """A message sent every ``period_s`` from :meth:`CanSource.poll`, with values from a dict or a
    callable returning one. ``update()`` replaces the values, ``stop()`` ends it."""

    def __init__(self, source: "CanSource", message: Any, values: Any, period_s: float, first_s: float):
        self._source = source
        self.message = message
        self.values = values
        self.period_s = period_s
        self.next_s = first_s
        self.active = True

    def update(self, values: Any) -> None:
        self.values = values

    def stop(self) -> None:
        self.active = False


class CanSource(Closing):
    """Latest-value CAN reader and sender over a ``can.BusABC`` and a ``cantools`` database.

    ``mapping`` (a :class:`SignalMapping` or a path) names the tracked signals; ``signals`` adds more
    ``"MESSAGE.Signal"`` names. A signal is stale when older than ``stale_after_s`` (default
    ``stale_cycles`` × its message's DBC cycle time, times the number of multiplexer values for a
    multiplexed signal, or 0.1 s without a cycle time). ``restart(bus)`` is called during bus-off every
    ``restart_after_s`` and may return a new bus. ``max_poll_s`` bounds the time one :meth:`poll`
    spends decoding (default :attr:`DEFAULT_MAX_POLL_S`).
    """

    #: A poll's decoding budget by default: a fifth of a 10 ms control period (about 140 frames on a Pi 4).
    DEFAULT_MAX_POLL_S = 0.002

    def __init__(
        self,
        bus: Any,
        db: Any,
        mapping: SignalMapping | str | None = None,
        *,
        signals: Iterable[str] = (),
        clock: Clock | None = None,
        stale_after_s: float | None = None,
        stale_cycles: float = 3.0,
        restart: Callable[[Any], Any] | None = None,
        restart_after_s: float = 0.5,
        send_timeout_s: float | None = 0.0,
        max_poll_s: float | None = None,
        units: Mapping[str, str] | None = None,
    ):
        self._bus = None
        if isinstance(mapping, (str, os.PathLike)):
            mapping = load_mapping(str(mapping))
        self.mapping = mapping if mapping is not None else SignalMapping(features={})
        self.db = db
        self.clock = clock if clock is not None else MonotonicClock()
        self.stats = CanStats()
        self.restart = restart
        self.restart_after_s = float(restart_after_s)
        self.send_timeout_s = send_timeout_s
        self.max_poll_s = self.DEFAULT_MAX_POLL_S if max_poll_s is None else float(max_poll_s)
        if not self.max_poll_s > 0:
            raise EdgeValueError(f"max_poll_s must be > 0 s (a poll's decoding budget), got {max_poll_s!r}")
        self.bus_off = False
        self.last_error: str = ""
        self._bus_off_since_s = 0.0
        self._last_restart_s = -math.inf
        self._probe = False
        self._consecutive_send_errors = 0
        self._periodic: list[PeriodicSend] = []
        self._published: dict[str, dict[str, float]] = {}

        self._build_table(signals, stale_after_s, stale_cycles, dict(units or {}))
        self._can = import_optional("can", "python-can", "drivers")
        self._bus = bus

    # ---- set-up -------------------------------------------------------------------------------
    def _build_table(self, signals: Iterable[str], stale_after_s: float | None, stale_cycles: float,
                     units: dict[str, str]) -> None:
        """The latest-value table: one slot per tracked signal, found by its "MESSAGE.Signal" name or a
        feature alias, holding the model's value (the entry's conversion applied); per frame id, the
        (signal, slot, DBC min, DBC max, gain, bias, sign bit, its negative value) it decodes."""
        entries, self._outputs = resolve_mapping(self.mapping, self.db, units)
        names: list[str] = list(entries)
        names += [s for s in signals if s not in names]
        self._index: dict[str, int] = {}
        limit = stale_after_s if stale_after_s is not None else self.mapping.stale_after_s
        stale = []
        by_frame: dict[int, list[tuple[str, int, float, float, float, float, str | None, int]]] = {}
        self._messages: dict[int, Any] = {}
        for i, qualified in enumerate(names):
            message, signal = find_signal(self.db, qualified)
            self._index[qualified] = i
            key = _frame_key(message.frame_id, message.is_extended_frame)
            self._messages[key] = message
            lo = -math.inf if signal.minimum is None else float(signal.minimum)
            hi = math.inf if signal.maximum is None else float(signal.maximum)
            entry = entries.get(qualified) or SignalEntry(qualified, qualified)
            by_frame.setdefault(key, []).append((signal.name, i, lo, hi, entry.gain, entry.bias, entry.sign,
                                                 entry.negative_when))
            cycle_s = (message.cycle_time or 0) / 1000.0 * pages_per_rotation(message, signal)
            stale.append(limit if limit is not None else (stale_cycles * cycle_s if cycle_s > 0 else 0.1))
        for feature, qualified in list(self.mapping.features.items()) + list(self.mapping.targets.items()):
            self._index.setdefault(feature, self._index[qualified])
        self._decoders = by_frame
        self._names = names
        self.values = np.full(len(names), np.nan)
        self.times_s = np.full(len(names), -np.inf)
        self.stale_after_s = np.array(stale, dtype=float)
        self._feature_idx = np.array([self._index[f] for f in self.mapping.features], dtype=int)

    @property
    def bus(self) -> Any:
        return self._bus

    # ---- lifecycle ---------------------------------------------------------------------------
    def close(self) -> None:
        """Stop periodic sends and drop the bus reference (the caller owns and shuts down the bus).
        Safe to call twice."""
        for task in self._periodic:
            task.stop()
        self._periodic.clear()
        self._bus = None

    # ---- receiving ---------------------------------------------------------------------------
    def poll(self, timeout_s: float = 0.0, max_frames: int = 1000, max_poll_s: float | None = None) -> int:
        """Decode the frames waiting on the bus (waiting up to ``timeout_s`` for the first), then send
        the periodic messages that are due. Returns the number of frames read.

        Decoding stops after ``max_frames`` frames or once ``max_poll_s`` (default: the source's
        ``max_poll_s``) of the source's clock has passed since the first frame; the rest wait on the bus
        for the next poll and the stop is counted in ``stats.deferred_polls``. At least one frame is
        decoded per poll, and the periodic sends go out either way."""
        if self._bus is None:
            raise OperationError("CanSource is closed; create a new one")
        budget_s = self.max_poll_s if max_poll_s is None else max_poll_s
        clock = self.clock
        n = 0
        timeout = timeout_s
        started_s = 0.0
        while True:
            if n >= max_frames or (n and clock.now() - started_s >= budget_s):
                self.stats.deferred_polls += 1
                break
            try:
                msg = self._bus.recv(timeout)
            except self._can.CanError as exc:
                self.stats.bus_errors += 1
                self.last_error = f"receive failed: {exc}"
                break
            if msg is None:
                break
            if n == 0:
                started_s = clock.now()  # the budget is for decoding: the wait for the first frame is not work
            timeout = 0.0
            n += 1
            self.handle(msg)
        self._service_periodic()
        return n

    def handle(self, msg: Any) -> None:
        """Decode one ``can.Message`` into the table (what :meth:`poll` does per frame; public so a
        ``can.Notifier`` listener can feed it)."""
        stats = self.stats
        stats.frames += 1
        if msg.is_error_frame:
            self._on_error_frame(msg.arbitration_id)
            return
        key = msg.arbitration_id | _EXTENDED_KEY if msg.is_extended_id else msg.arbitration_id
        decoders = self._decoders.get(key)
        if decoders is None:
            stats.unknown_id += 1
            return
        if self.bus_off:
            self._end_bus_off("a data frame arrived")
        message = self._messages[key]
        data = msg.data
        if len(data) != message.length:
            stats.bad_dlc += 1
            return
        try:
            decoded = message.decode(data, decode_choices=False)
        except Exception:  # cantools raises DecodeError and struct errors on garbage
            stats.decode_errors += 1
            return
        t_s = self.clock.now()
        values, times = self.values, self.times_s
        for name, i, lo, hi, gain, bias, sign, negative_when in decoders:
            v = decoded.get(name)
            if v is None:  # a multiplexed signal this frame's multiplexer value does not carry
                continue
            if lo <= v <= hi:  # the DBC's range, in the DBC's units
                if sign is not None and decoded.get(sign) == negative_when:
                    v = -v
                values[i] = v * gain + bias
                times[i] = t_s
            else:
                stats.out_of_range += 1
        stats.decoded += 1

    def _on_error_frame(self, err_class: int) -> None:
        self.stats.error_frames += 1
        if err_class & CAN_ERR_RESTARTED:
            self._end_bus_off("the controller restarted")
        elif err_class & CAN_ERR_BUSOFF:
            self._enter_bus_off("error frame CAN_ERR_BUSOFF")

    def _enter_bus_off(self, why: str) -> None:
        if not self.bus_off:
            self.bus_off = True
            self.stats.bus_off_events += 1
            self._bus_off_since_s = self.clock.now()
            self._last_restart_s = self._bus_off_since_s
        self.last_error = f"bus-off: {why}"

    def _end_bus_off(self, why: str) -> None:
        if self.bus_off:
            self.bus_off = False
            self.stats.recoveries += 1
            self.last_error = f"recovered from bus-off: {why}"

    # ---- reading the table -------------------------------------------------------------------
    def value(self, name: str) -> SignalValue:
        """The latest value of a feature name or ``"MESSAGE.Signal"`` (in the model's units: the
        mapping entry's conversion and sign bit applied)."""
        try:
            i = self._index[name]
        except KeyError:
            raise EdgeValueError(f"CAN signal {name!r} is not tracked; tracked: {', '.join(self._index)}") from None
        age = self.clock.now() - self.times_s[i]
        return SignalValue(float(self.values[i]), float(self.times_s[i]), float(age), bool(age > self.stale_after_s[i]))

    def features(self, out: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The mapping's features in order as float32 (into ``out`` if given) and a bool stale mask.
        A signal never received is NaN and stale."""
        idx = self._feature_idx
        if out is None:
            out = np.empty(len(idx), dtype=np.float32)
        out[:] = self.values[idx]
        age = self.clock.now() - self.times_s[idx]
        return out, age > self.stale_after_s[idx]

    def fresh(self) -> bool:
        """True when every mapped feature is fresh."""
        return not bool(self.features()[1].any())

    def health(self) -> dict[str, Any]:
        """A summary for logs and safe-state decisions: bus-off, the last error, stale features."""
        _, stale = self.features()
        return {
            "bus_off": self.bus_off,
            "last_error": self.last_error,
            "stale_features": [f for f, s in zip(self.mapping.features, stale, strict=True) if s],
            "frames": self.stats.frames,
            "dropped": self.stats.unknown_id + self.stats.bad_dlc + self.stats.out_of_range + self.stats.decode_errors,
        }

    @property
    def feature_names(self) -> list[str]:
        return list(self.mapping.features)

    # ---- sending -------------------------------------------------------------------------
    def send(self, message_name: str, values: Mapping[str, float]) -> bool:
        """Encode ``values`` (DBC signal names) as ``message_name`` and send it. Values outside the
        DBC range are clipped (the receiver would drop them); a value that is not a finite number (NaN,
        ±inf, a string, None) raises :class:`EdgeValueError` naming the signal and the value, and
        nothing is sent. A multiplexed message needs its multiplexer's value and the signals that value
        carries. Returns False when the frame was not sent (bus-off, or a send error, counted and kept
        in ``last_error``)."""
        message = find_message(self.db, message_name)
        data = self._encode(message, values)
        return self._send_frame(message, data)

    def publish(self, outputs: Mapping[str, float]) -> bool:
        """Send model outputs by their mapping names (``mapping.outputs``), grouping signals into their
        messages; signals not given keep the value last published (0 at first). Values are checked as
        in :meth:`send`, all before the first frame goes out: a refused value sends nothing and is not
        kept."""
        grouped: dict[str, dict[str, Any]] = {}
        for name, value in outputs.items():
            entry = self._outputs.get(name)
            if entry is None:
                raise EdgeValueError(f"output {name!r} is not in the mapping's outputs ({', '.join(self.mapping.outputs)})")
            sigs = grouped.setdefault(entry.message_name, {})
            if entry.identity or isinstance(value, (str, bytes)) or value is None:
                sigs[entry.signal_name] = value  # as it is (encodable_values refuses what is not a number)
                continue
            sigs[entry.signal_name], negative = entry.to_dbc(float(value))
            if entry.sign is not None:
                sigs[entry.sign] = entry.negative_when if negative else 1 - entry.negative_when
        frames = []
        for msg_name, sigs in grouped.items():
            message = find_message(self.db, msg_name)
            previous = self._published.get(msg_name) or {s.name: 0.0 for s in message.signals}
            frames.append((message, {**previous, **sigs}))
        encoded = [(message, values, self._encode(message, values)) for message, values in frames]
        ok = True
        for message, values, data in encoded:
            self._published[message.name] = values
            ok = self._send_frame(message, data) and ok
        return ok

    def start_periodic(self, message_name: str, values: Mapping[str, float] | Callable[[], Mapping[str, float]], period_s: float | None = None) -> PeriodicSend:
        """Send ``message_name`` every ``period_s`` (default: its DBC cycle time) from :meth:`poll`."""
        message = find_message(self.db, message_name)
        if period_s is None:
            if not message.cycle_time:
                raise EdgeValueError(f"message {message_name} has no cycle time in the DBC; pass period_s")
            period_s = message.cycle_time / 1000.0
        if period_s <= 0:
            raise EdgeValueError(f"period_s must be > 0, got {period_s}")
        task = PeriodicSend(self, message, values, float(period_s), self.clock.now())
        self._periodic.append(task)
        return task

    def _service_periodic(self) -> None:
        if not self._periodic:
            return
        now = self.clock.now()
        for task in list(self._periodic):
            if not task.active:
                self._periodic.remove(task)
                continue
            if now + 1e-9 >= task.next_s:
                values = task.values() if callable(task.values) else task.values
                try:
                    data = self._encode(task.message, values)
                except EdgeValueError as exc:  # a bad estimate must not stop the receiving side of poll()
                    self.stats.refused_sends += 1
                    self.last_error = f"periodic send refused: {exc}"
                else:
                    self._send_frame(task.message, data)
                task.next_s += task.period_s
                if task.next_s < now:  # fell far behind: do not burst, resume the cadence from now
                    task.next_s = now + task.period_s

    def _try_restart(self, now: float) -> None:
        if now - self._last_restart_s < self.restart_after_s:
            return
        self._last_restart_s = now
        if self.restart is not None:
            new_bus = self.restart(self._bus)
            if new_bus is not None:
                self._bus = new_bus
        self._probe = True

    @staticmethod
    def _encode(message: Any, values: Mapping[str, Any]) -> bytes:
        return message.encode(encodable_values(message, values), scaling=True, strict=True)

    def _send_frame(self, message: Any, data: bytes) -> bool:
        if self._bus is None:
            raise OperationError("CanSource is closed; create a new one")
        if self.bus_off:
            self._try_restart(self.clock.now())
            if not self._probe:
                self.stats.held_sends += 1
                return False
        self._probe = False
        msg = self._can.Message(arbitration_id=message.frame_id, data=data, is_extended_id=message.is_extended_frame,
                                is_fd=message.is_fd)
        try:
            self._bus.send(msg, timeout=self.send_timeout_s)
        except self._can.CanError as exc:
            self.stats.send_errors += 1
            self._consecutive_send_errors += 1
            self.last_error = f"send of {message.name} failed: {exc}"
            # One failure can be a full transmit queue; a controller in bus-off fails every send.
            state = getattr(self._bus, "state", None)
            if state == self._can.BusState.ERROR or self._consecutive_send_errors >= 3:
                self._enter_bus_off(f"send of {message.name} failed: {exc}")
            return False
        self._consecutive_send_errors = 0
        self.stats.sent += 1
        if self.bus_off:
            self._end_bus_off("a send succeeded")
        return True

    def __repr__(self) -> str:
        return f"CanSource({len(self._names)} signals, {len(self._decoders)} frame ids, bus_off={self.bus_off})"


def _frame_key(frame_id: int, extended: bool) -> int:
    return frame_id | _EXTENDED_KEY if extended else frame_id
