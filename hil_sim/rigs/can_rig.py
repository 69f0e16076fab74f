"""What the CAN rigs share: a virtual ECU and an app on one ``edge_sim`` medium, run in lockstep.

The van, traction, EV brake, hybrid and tyre-load rigs (:mod:`hil_sim.rigs.van`,
:mod:`~hil_sim.rigs.traction`, :mod:`~hil_sim.rigs.ev_brake`, :mod:`~hil_sim.rigs.hybrid`,
:mod:`~hil_sim.rigs.tyre_load`) each wire a plant to a
:class:`~hil_sim.devices.can_node.VirtualCanNode` (the vehicle's ECU) and a device app from
``edge.apps`` on two bus objects of one ``can.Bus(interface="edge_sim")`` channel. This module holds
that wiring once:

- :func:`noise_table` / :func:`noisy_sensors`: the ECU's seeded Gaussian sensor noise;
- :func:`load_rig_model`: a bundle path loaded once for the run (a loaded model or a flash target
  directory passes through);
- :class:`CanRig`: the medium, the ECU node, the app and a :class:`~edge.control.handoff.SlotReader`
  on its slot, closed in order (reader, app, node, then the buses); :meth:`CanRig.run` runs the app's
  loop and records, each cycle, what the rig asks for plus the app's answer frame as the ECU decodes
  it off the wire and the slot as the reader reads it;
- :class:`CanRigResult`: the per-cycle records and figures every rig returns (each rig's result
  adds its own truth and estimates);
- :func:`frame_loss_faults` and :func:`print_report`: the ``edge run X --sim`` command line's
  ``--frame-loss ONSET:DURATION[:P]`` and its printing.

Not modelled here: see each rig (no transport latency, arbitration or bus load).

Example::

    with CanRig(clock, sensors, messages=("VAN_IMU", "VAN_CHASSIS"), mapping="van", node_name="van_ecu",
                channel_prefix="van", faults=faults) as rig:
        app = rig.attach(open_van_estimator(model, rig.app_bus, rig.mapping, db=rig.db, clock=clock))
        loop_stats, rows = rig.run(10.0, lambda est, tick: {"est": est.roll_rad}, "VAN_ESTIMATE", ("RollAngle",))
"""

from __future__ import annotations

import collections
import itertools
import json
import math
import os
import sys
from dataclasses import dataclass, field
from typing import Any, Callable, ClassVar, Iterable, Mapping, Sequence

import numpy as np

from edge.errors import EdgeValueError
from hil_sim.faults import Fault, FaultSchedule

_channels = itertools.count()


@dataclass(kw_only=True)
class CanRigResult:
    """What a CAN rig's run returns, per cycle (arrays of N cycles) and in all; each rig's result
    subclass adds the plant's truth and the app's estimates.

    ``backend``/``artifact``: what the app ran; ``t_s``; ``valid`` the app's flag; ``reasons`` why a
    cycle was invalid ("" when valid); ``wire`` the app's answer frame as the ECU decoded it that
    cycle (NaN when none); ``slot`` what a SlotReader read; ``metrics`` the rig's figures; ``loop``
    the loop's stats; ``app_stats`` / ``can_stats`` the app's and the CAN side's counters;
    ``versions`` the installed version each cycle ran ("" without hot reload); ``reload_events``
    the reloader's events, oldest first; ``plot_path`` the PNG written, if any.
    """

    backend: str
    artifact: str
    t_s: np.ndarray
    valid: np.ndarray
    reasons: list[str]
    wire: np.ndarray
    slot: np.ndarray
    metrics: dict[str, Any]
    loop: Any
    app_stats: dict[str, Any]
    can_stats: dict[str, Any]
    plot_path: str | None = None
    versions: list[str] = field(default_factory=list)
    reload_events: list[str] = field(default_factory=list)

    #: The summary's names for :attr:`metrics` and :attr:`app_stats`.
    metrics_key: ClassVar[str] = "metrics_over_valid_cycles"
    stats_key: ClassVar[str] = "estimator"

    def _summary_head(self) -> dict[str, Any]:
        """The run's own description, first in the summary (the manoeuvre, scenario, seed…)."""
        return {}

    def _summary_extra(self) -> dict[str, Any]:
        """The rig's own counters, after the app's in the summary."""
        return {}

    def summary(self) -> dict[str, Any]:
        """The run as JSON-able values (``edge run X --sim --json``)."""
        return {**self._summary_head(), "backend": self.backend, "artifact": self.artifact,
                "cycles": int(len(self.t_s)), "valid_cycles": int(self.valid.sum()),
                self.metrics_key: self.metrics, self.stats_key: self.app_stats, **self._summary_extra(),
                "can": self.can_stats, "loop": str(self.loop), "plot": self.plot_path}


def noise_table(noise: Any, default: Mapping[str, float]) -> dict[str, float]:
    """Sensor-noise standard deviations (signal name → std, in the signal's units): ``None`` for none,
    ``"default"`` for ``default`` (the training set's), or a mapping."""
    if noise is None:
        return {}
    if isinstance(noise, str):
        if noise != "default":
            raise EdgeValueError(f"noise must be None, 'default' or a dict signal -> std, got {noise!r}")
        return dict(default)
    return {k: float(v) for k, v in dict(noise).items()}


def noisy_sensors(signals_at: Callable[[float], dict[str, float]], noise_std: Mapping[str, float],
                  rng: np.random.Generator) -> Callable[[float], dict[str, float]]:
    """The ECU's sensor callback: ``signals_at(t_s)`` (which must bring the plant to ``t_s``: a frame
    carries the plant's state at its send instant) plus Gaussian noise drawn from ``rng``, one draw per
    noisy signal in sorted name order (so a seed gives the same run twice)."""
    names = sorted(noise_std)

    def sensors(t_s: float) -> dict[str, float]:
        s = signals_at(t_s)
        for name in names:
            if name in s and noise_std[name] > 0:
                s[name] += float(rng.normal(0.0, noise_std[name]))
        return s

    return sensors


def load_rig_model(bundle: Any, backend: str = "auto", *, allow_target_dir: bool = False) -> tuple[Any, Any]:
    """(what to hand the app's opener, the model this call loaded or None: the caller closes it). A
    bundle path is loaded with one thread; a loaded model passes through, and so does a flash target
    directory when ``allow_target_dir`` (the app then hot-reloads from it)."""
    if isinstance(bundle, (str, os.PathLike)) and not (allow_target_dir and os.path.isdir(bundle)):
        from edge.runtime import load

        model = load(bundle, backend=backend, num_threads=1)
        return model, model
    return bundle, None


def frame_loss_faults(spec: str | None, target: str, seed: int = 7) -> FaultSchedule:
    """The ``--frame-loss ONSET:DURATION[:P]`` option (seconds, probability 0..1, default 1) as a
    FaultSchedule losing ``target`` frames; an empty schedule when ``spec`` is empty."""
    faults = FaultSchedule(seed=seed)
    if spec:
        try:
            parts = [float(p) for p in spec.split(":")]
            onset, duration = parts[0], parts[1]
            probability = parts[2] if len(parts) > 2 else 1.0
        except (ValueError, IndexError):
            raise EdgeValueError(f"--frame-loss: expected ONSET:DURATION[:P] in seconds, got {spec!r}") from None
        faults.add(Fault("can_frame_loss", onset, duration, target=target, magnitude=probability))
    return faults


def print_report(result: Any, as_json: bool, lines: Callable[[], Iterable[str]]) -> int:
    """Print a rig result for ``edge run X --sim``: its summary as JSON, or ``lines()`` then the loop's
    figures and the plot's path. Returns the exit code 0."""
    if as_json:
        print(json.dumps(result.summary(), indent=2))
    else:
        for line in lines():
            print(line)
        print(f"  loop: {result.loop}")
        if result.plot_path:
            print(f"  plot: {result.plot_path}")
    sys.stdout.flush()
    return 0


class CanRig:
    """An ``edge_sim`` CAN channel with the vehicle's ECU node on one bus object and an app's bus on
    another; the app and a SlotReader on its slot join with :meth:`attach`.

    ``sensors(t_s)`` gives the ECU the plant's signals (mapping names and units) at a send instant;
    ``messages`` the frames it sends; ``mapping`` the shipped mapping's name
    (:func:`~hil_sim.devices.can_node.vehicle_mapping`); ``faults`` the ECU's FaultSchedule.
    ``channel``/``can_root``: the medium (default: a fresh ``<channel_prefix>-<pid>-<n>`` channel under
    the default root). A context manager; :meth:`close` is safe twice.
    """

    def __init__(self, clock: Any, sensors: Callable[[float], dict[str, float]], *, messages: Sequence[str],
                 mapping: str, node_name: str, channel_prefix: str, faults: FaultSchedule,
                 channel: str | None = None, can_root: str | None = None):
        import can

        from hil_sim.devices.can_node import VirtualCanNode, load_vehicle_db, vehicle_mapping

        self.node_bus = self.app_bus = self.node = self.app = self.reader = None
        self._wire_width = 0
        self.clock = clock
        self.db = load_vehicle_db()
        self.mapping = vehicle_mapping(mapping)
        self.channel = channel or f"{channel_prefix}-{os.getpid()}-{next(_channels)}"
        try:
            self.node_bus = can.Bus(interface="edge_sim", channel=self.channel, root=can_root)
            self.app_bus = can.Bus(interface="edge_sim", channel=self.channel, root=can_root)
            self.node = VirtualCanNode(self.node_bus, self.db, sensors, clock, messages=tuple(messages),
                                       signal_map=self.mapping, faults=faults, name=node_name)
        except BaseException:
            self.close()
            raise

    def attach(self, app: Any) -> Any:
        """Take the app (built on :attr:`app_bus`; the rig closes it) and open a reader on its slot."""
        from edge.control.handoff import SlotReader

        self.app = app
        self.reader = SlotReader(app.writer.name, clock=self.clock)
        return app

    def wire(self, message: str, signals: Sequence[str]) -> tuple[float, ...]:
        """``message``'s ``signals`` as the ECU decoded them this instant (NaN each when none arrived)."""
        self.node.poll_received()
        got = self.node.received.get(message)
        if got is not None and got[0] == self.clock.now():
            return tuple(float(getattr(got[1][s], "value", got[1][s])) for s in signals)
        return (math.nan,) * len(signals)

    def run(self, duration_s: float, record: Callable[[Any, Any], Mapping[str, Any]], wire_message: str,
            wire_signals: Sequence[str], *, at: Sequence[tuple[float, Callable[[Any], Any]]] = (),
            before_step: Callable[[Any, float], Any] | None = None) -> tuple[Any, dict[str, list]]:
        """Run the app's loop for ``duration_s`` simulated seconds. Each cycle: the ``at`` actions due
        (``(t_s, callable)`` pairs, each called once with the app when the simulated time reaches
        ``t_s``), ``before_step(app, t_s)``, the app's step, then ``record(output, tick)``'s fields,
        the cycle's ``wire`` (see :meth:`wire`), ``slot`` and ``version`` (the installed version the
        app ran, "" without hot reload) are appended to the rows. Returns (the loop's stats, rows:
        field name → list over the cycles)."""
        app, reader = self.app, self.reader
        self._wire_width = len(wire_signals)
        pending = sorted(at, key=lambda item: item[0])
        rows: dict[str, list] = collections.defaultdict(list)

        def step(tick) -> None:
            while pending and pending[0][0] <= tick.start_s:
                pending.pop(0)[1](app)
            if before_step is not None:
                before_step(app, tick.start_s)
            out = app.step(tick)
            fields = dict(record(out, tick))
            fields["wire"] = self.wire(wire_message, wire_signals)
            fields["slot"] = reader.read().values
            reloader = getattr(app, "reloader", None)
            fields["version"] = reloader.version if reloader is not None else ""
            for key, value in fields.items():
                rows[key].append(value)

        return app.run(duration_s=duration_s, step=step), rows

    def result_fields(self, loop_stats: Any, rows: Mapping[str, list]) -> dict[str, Any]:
        """The :class:`CanRigResult` fields of a run from :meth:`run`'s return values (the rig's
        ``record`` gives each cycle's ``t``, ``valid`` and ``reason``); the rig adds ``metrics`` and
        its own."""
        model = self.app.model
        return {"backend": model.selection.backend, "artifact": model.selection.artifact,
                "t_s": np.array(rows["t"]), "valid": np.array(rows["valid"], dtype=bool), "reasons": list(rows["reason"]),
                "wire": np.array(rows["wire"], dtype=np.float64).reshape(-1, self._wire_width),
                "slot": np.array(rows["slot"], dtype=np.float64).reshape(-1, len(self.reader.fields)),
                "loop": loop_stats, "app_stats": self.app.stats.as_dict(), "can_stats": self.can_stats(),
                "versions": list(rows["version"]), "reload_events": self.reload_events()}

    def reload_events(self) -> list[str]:
        """The app's model reloader's events, oldest first (none without hot reload)."""
        reloader = getattr(self.app, "reloader", None)
        return [str(e) for e in reloader.events] if reloader is not None else []

    def can_stats(self) -> dict[str, Any]:
        """The app's CanSource counters and the ECU's sent / lost frames."""
        return {"source": dict(self.app.source.stats.__dict__), "ecu_sent": self.node.sent, "ecu_lost": self.node.lost,
                "bus_off": self.app.source.bus_off}

    def close(self) -> None:
        """Close the reader, the app and the node, then shut both buses down. Safe to call twice."""
        closers = (self.reader, self.app, self.node)
        buses = (self.app_bus, self.node_bus)
        self.reader = self.app = self.node = self.app_bus = self.node_bus = None
        for closer in closers:
            if closer is not None:
                closer.close()
        for bus in buses:
            if bus is not None:
                bus.shutdown()

    def __enter__(self) -> "CanRig":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

