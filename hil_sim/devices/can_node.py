"""A virtual ECU: encodes a plant's signals into the DBC's frames and sends each at its cycle time.

:class:`VirtualCanNode` takes any ``can.BusABC`` (``edge_sim`` across processes, python-can's
``virtual`` in-process), the same ``cantools`` database the driver decodes, and the plant's
``signals(t_s) -> dict[str, float]`` (or ``signals()``, e.g. ``VehicleModel.signals``; values may be
(B,) arrays of a batched plant, ``batch_index`` picks the run). Keys are a mapping's feature names
(``signal_map``), DBC ``"MESSAGE.Signal"`` names or bare signal names, looked up in that order. Signals named ``*Counter``
are filled by the node (alive counters). Values outside the DBC range are clipped, as an ECU saturates.

Timing: on a :class:`~hil_sim.clock.SimClock` each message is a ticker with its DBC cycle time, so
frames are on the bus exactly when they are due in simulated time; on a wall clock,
:meth:`VirtualCanNode.start` runs a sender thread. Faults (``can_frame_loss``, ``can_delay``,
``bus_off``, targeted at the node's ``name`` or a message name) act on the wire: frames vanish, are
held back, or the node signals bus-off with error frames and goes silent until it signals restart.

Not modelled: arbitration delays between frames due at the same instant (they go out in DBC order),
CRC/counter protection beyond the alive counter, and transmit-queue limits.

Example::

    node = VirtualCanNode(can.Bus(interface="edge_sim", channel="van"), load_vehicle_db(),
                          plant.can_signals, clock, messages=["VAN_IMU", "VAN_CHASSIS"])
    clock.sleep(1.0)    # 50 frames of each message are now on the bus
"""

from __future__ import annotations

import inspect
import math
import os
import threading
from typing import Any, Callable, Iterable, Mapping

import can
import numpy as np

from edge.drivers.can_mapping import SignalMapping, clip_to_signal_range, find_signal, load_database, load_mapping
from edge.drivers.can_source import CAN_ERR_BUSOFF, CAN_ERR_RESTARTED
from edge.drivers.can_units import SignalEntry, resolve_entry
from edge.errors import EdgeValueError
from hil_sim.faults import FaultSchedule

DATA_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "data")
VEHICLES_DBC = os.path.join(DATA_DIR, "vehicles.dbc")
MAPPINGS = {
    "van": os.path.join(DATA_DIR, "van.mapping.json"),
    "formula_student": os.path.join(DATA_DIR, "formula_student.mapping.json"),
    "ev_dyno": os.path.join(DATA_DIR, "ev_dyno.mapping.json"),
    "hybrid": os.path.join(DATA_DIR, "hybrid.mapping.json"),
    "tyre_load": os.path.join(DATA_DIR, "tyre_load.mapping.json"),
}


def load_vehicle_db() -> Any:
    """The DBC of the project's simulated vehicles (van, Formula-Student car, EV on a dyno, a car's
    front-left corner)."""
    return load_database(VEHICLES_DBC)


def vehicle_mapping(vehicle: str) -> SignalMapping:
    """The shipped feature mapping of one of :data:`MAPPINGS` (``"van"``, ``"formula_student"``,
    ``"ev_dyno"``, ``"hybrid"``, ``"tyre_load"``)."""
    if vehicle not in MAPPINGS:
        raise EdgeValueError(f"vehicle must be one of {', '.join(MAPPINGS)}, got {vehicle!r}")
    return load_mapping(MAPPINGS[vehicle])


def _entries_by_signal(db: Any, signal_map: SignalMapping | Mapping[str, str] | None,
                       units: Mapping[str, str] | None) -> dict[str, SignalEntry]:
    """"MESSAGE.Signal" → the mapping entry of the plant's value sent in it: with ``units`` (the plant's
    unit per name), resolved so that ``to_dbc`` turns the plant's value into the DBC's units and sign bit."""
    if isinstance(signal_map, SignalMapping):
        named = [*signal_map.entries["features"].values(), *signal_map.entries["targets"].values()]
    else:
        named = [SignalEntry(name, qualified) for name, qualified in (signal_map or {}).items()]
    entries = {}
    for entry in named:
        if units is not None:
            _, signal = find_signal(db, entry.signal)
            entry = resolve_entry(entry, "features", signal.unit, units.get(entry.name))
        entries.setdefault(entry.signal, entry)
    return entries


def _takes_an_argument(fn: Callable[..., Any]) -> bool:
    try:
        params = inspect.signature(fn).parameters.values()
    except (TypeError, ValueError):  # builtins without a signature: assume they take the time
        return True
    return any(p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD, p.VAR_POSITIONAL) for p in params)


#: The fault kinds a CAN node injects (their targets: the node or one of its messages).
_CAN_FAULT_KINDS = ("can_frame_loss", "can_delay", "bus_off")


class VirtualCanNode:
    """Sends ``messages`` from ``signals(t_s)`` at their DBC cycle times (see the module docstring)."""

    def __init__(
        self,
        bus: Any,
        db: Any,
        signals: Callable[[float], Mapping[str, float]],
        clock: Any,
        *,
        messages: Iterable[str],
        signal_map: SignalMapping | Mapping[str, str] | None = None,
        faults: FaultSchedule | None = None,
        name: str = "can",
        start: bool = True,
        batch_index: int = 0,
        units: Mapping[str, str] | None = None,
        cycle_times_s: Mapping[str, float] | None = None,
        fill_missing: bool = False,
    ):
        self.bus = bus
        self.db = db
        # A plant's signals() may take the time or not (it answers for its present either way).
        self.signals = signals if _takes_an_argument(signals) else (lambda t_s, f=signals: f())
        self.batch_index = int(batch_index)
        self.clock = clock
        self.faults = faults if faults is not None else FaultSchedule()
        self.name = name
        # "MESSAGE.Signal" -> the mapping entry whose conversion turns the plant's value into the DBC's
        self._entries = _entries_by_signal(db, signal_map, units)
        self._alias = {qualified: entry.name for qualified, entry in self._entries.items()}
        self.fill_missing = bool(fill_missing)
        self.messages = [db.get_message_by_name(m) for m in messages]
        self.periods_s = {}
        for m in self.messages:
            period_s = (cycle_times_s or {}).get(m.name) or (m.cycle_time or 0) / 1000.0
            if not period_s:
                raise EdgeValueError(f"message {m.name} has no GenMsgCycleTime in the DBC; the node cannot schedule it "
                                     "(pass cycle_times_s={name: period})")
            self.periods_s[m.name] = float(period_s)
        self._check_fault_targets()
        self.sent = 0
        self.lost = 0
        self.received: dict[str, tuple[float, dict[str, float]]] = {}
        self._counters: dict[str, int] = {}
        self._cache_t: float | None = None
        self._cache: Mapping[str, float] = {}
        self._held: list[tuple[float, can.Message]] = []
        self._in_bus_off = False
        self._tickers: list[int] = []
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        if start and hasattr(clock, "add_ticker"):
            self.attach()

    # ---- scheduling ------------------------------------------------------------------------
    def attach(self) -> None:
        """Register one ticker per message (and a 1 ms flush ticker for delay faults) on a SimClock."""
        for m in self.messages:
            self._tickers.append(self.clock.add_ticker(self.periods_s[m.name], lambda t, m=m: self.tick(m, t)))
        if any(f.kind == "can_delay" for f in self.faults.faults):
            self._tickers.append(self.clock.add_ticker(0.001, self._flush_held))

    def start(self) -> None:
        """Run the sender on a thread against a wall clock (``clock.sleep_until``); ``stop()`` ends it."""
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"VirtualCanNode[{self.name}]", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        due = {m.name: self.clock.now() for m in self.messages}
        while not self._stop.is_set():
            t = min(due.values())
            self.clock.sleep_until(t)
            for m in self.messages:
                if due[m.name] <= t:
                    self.tick(m, t)
                    due[m.name] += self.periods_s[m.name]
            self._flush_held(t)

    def stop(self, timeout_s: float = 1.0) -> None:
        """Remove the tickers / join the thread (within ``timeout_s``). Safe to call twice."""
        for handle in self._tickers:
            self.clock.remove_ticker(handle)
        self._tickers.clear()
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout_s)

    close = stop

    # ---- one frame -------------------------------------------------------------------------
    def tick(self, message: Any, t_s: float) -> None:
        """Encode and send ``message`` for time ``t_s`` (what the ticker calls)."""
        self._flush_held(t_s)
        if self._update_bus_off(t_s):
            return
        frame = can.Message(
            arbitration_id=message.frame_id,
            data=self.encode(message, t_s),
            is_extended_id=message.is_extended_frame,
            is_fd=message.is_fd,
            timestamp=t_s,
        )
        targets = (self.name, message.name)
        if self.faults.chance("can_frame_loss", t_s, targets):
            self.lost += 1
            return
        delay_s = self.faults.magnitude("can_delay", t_s, targets)
        if delay_s > 0:
            self._held.append((t_s + delay_s, frame))
            return
        self._send(frame)

    def _check_fault_targets(self) -> None:
        """Refuse a CAN fault aimed at a message this node does not send: it would never fire, and a
        fault run that injects nothing passes for a robust app (e.g. a rig's default target under a
        foreign DBC, where the frames have other names)."""
        known = {None, "can", self.name, *(m.name for m in self.messages)}
        for fault in self.faults.faults:
            if fault.kind in _CAN_FAULT_KINDS and fault.target not in known:
                raise EdgeValueError(f"{fault.kind} fault targets {fault.target!r}, which node {self.name!r} does not "
                                     f"send; its messages: {', '.join(m.name for m in self.messages)} (or the node "
                                     f"{self.name!r} itself)")

    def encode(self, message: Any, t_s: float) -> bytes:
        """The frame's data bytes for the plant's state at ``t_s``."""
        if self._cache_t != t_s:
            self._cache = self.signals(t_s)
            self._cache_t = t_s
        values: dict[str, float] = {}
        signs: dict[str, float] = {}  # sign bits the mapped signals set
        for signal in message.signals:
            qualified = f"{message.name}.{signal.name}"
            alias = self._alias.get(qualified)
            if signal.name in signs:
                v = signs[signal.name]
            elif alias is not None and alias in self._cache:
                v, negative = self._entries[qualified].to_dbc(self._plant_value(self._cache[alias]))
                if self._entries[qualified].sign is not None:
                    sign_bit = self._entries[qualified].sign
                    signs[sign_bit] = self._entries[qualified].negative_when if negative else \
                        1 - self._entries[qualified].negative_when
                    if sign_bit in values:
                        values[sign_bit] = signs[sign_bit]
            elif qualified in self._cache:
                v = self._cache[qualified]
            elif signal.name in self._cache:
                v = self._cache[signal.name]
            elif signal.name.endswith("Counter"):
                v = self._counters.get(qualified, 0)
                self._counters[qualified] = (v + 1) % (1 << signal.length)
            elif self.fill_missing:  # a foreign DBC's signal the plant does not make: raw 0 (no bits set)
                values[signal.name] = float(signal.offset)
                continue
            else:
                raise EdgeValueError(
                    f"plant signals for {message.name} lack {signal.name!r} (also tried {qualified!r}"
                    + (f", {alias!r}" if alias else "") + f"); got {', '.join(self._cache)}"
                )
            v = self._plant_value(v)
            if math.isnan(v):
                v = 0.0
            values[signal.name] = clip_to_signal_range(signal, v)
        return message.encode(values, scaling=True, strict=False)

    def _plant_value(self, v: Any) -> float:
        if isinstance(v, np.ndarray):  # a batched plant: (B,) arrays, one run per node
            v = v.item() if v.size == 1 else v[self.batch_index]
        return float(v)

    def _send(self, frame: can.Message) -> None:
        try:
            self.bus.send(frame)
            self.sent += 1
        except can.CanError:
            self.lost += 1

    def _flush_held(self, t_s: float) -> None:
        if not self._held:
            return
        due = [f for f in self._held if f[0] <= t_s + 1e-12]
        if due:
            self._held = [f for f in self._held if f[0] > t_s + 1e-12]
            for _, frame in due:
                self._send(frame)

    def _update_bus_off(self, t_s: float) -> bool:
        active = self.faults.is_active("bus_off", t_s, self.name)
        if active and not self._in_bus_off:
            self._in_bus_off = True
            self._held.clear()  # a controller going bus-off loses its transmit queue
            self._error_frame(CAN_ERR_BUSOFF)
        elif not active and self._in_bus_off:
            self._in_bus_off = False
            self._error_frame(CAN_ERR_RESTARTED)
        return active

    def _error_frame(self, error_class: int) -> None:
        self.bus.send(can.Message(arbitration_id=error_class, is_error_frame=True, is_extended_id=False, dlc=8, data=bytes(8)))

    # ---- what the device sent back --------------------------------------------------------
    def poll_received(self) -> int:
        """Decode the frames other nodes sent (the estimates the device publishes) into ``received``:
        message name → (clock time, signal dict). Returns the number of frames read."""
        n = 0
        while True:
            msg = self.bus.recv(0.0)
            if msg is None:
                return n
            n += 1
            if msg.is_error_frame:
                continue
            try:
                message = self.db.get_message_by_frame_id(msg.arbitration_id)
                self.received[message.name] = (self.clock.now(), message.decode(msg.data, decode_choices=False))
            except Exception:  # unknown id or undecodable: a real ECU ignores it too
                continue
