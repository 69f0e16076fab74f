"""What the CAN rigs share: a virtual ECU and an app on one ``edge_sim`` medium, run in lockstep.

The van, traction, EV brake, hybrid and tyre-load rigs (:mod:`hil_sim.rigs.van`,
:mod:`~hil_sim.rigs.traction`, :mod:`~hil_sim.rigs.ev_brake`, :mod:`~hil_sim.rigs.hybrid`,
:mod:`~hil_sim.rigs.tyre_load`) each wire a plant to a
:class:`~hil_sim.devices.can_node.VirtualCanNode` (the vehicle's ECU) and a device app from
``edge.apps`` on two bus objects of one ``can.Bus(interface="edge_sim")`` channel. This module holds
that wiring and the run once:

- :class:`CanRigSpec`: what one rig is (its ECU's frames, mapping and noise, its plant, the app it
  opens, what it records each cycle, its result, plot and report lines) and :meth:`CanRigSpec.run`,
  the one run loop every rig's ``run_X_sim`` is; :meth:`CanRigSpec.run_from_args` is every rig's
  ``edge run X --sim``. :class:`VehicleRig` is the spec whose plant is a
  :class:`~hil_sim.plants.vehicle.VehiclePlant` driven through one manoeuvre (van, hybrid, traction);
- :func:`noisy_sensors`: the ECU's seeded Gaussian sensor noise (its table from the dataset's `noise_table`);
- :func:`load_rig_model`: a bundle path loaded once for the run (a loaded model or a flash target
  directory passes through);
- :class:`CanRig`: the medium, the ECU node, the app and a :class:`~edge.control.handoff.SlotReader`
  on its slot, closed in order (reader, app, node, then the buses); :meth:`CanRig.run` runs the app's
  loop and records, each cycle, what the rig asks for plus the app's answer frame as the ECU decodes
  it off the wire and the slot as the reader reads it;
- :class:`CanRigResult`: the per-cycle records and figures every rig returns (each rig's result
  adds its own truth and estimates); :class:`ManoeuvreResult` (a named manoeuvre's run) and
  :class:`CascadeResult` (a cascaded hybrid app's physics estimates and restarts) the parts rigs share;
- :func:`frame_loss_faults` and :func:`print_report`: the ``edge run X --sim`` command line's
  ``--frame-loss ONSET:DURATION[:P]`` and its printing; :func:`pyplot`, :func:`shade_invalid`,
  :func:`finish_figure`, :func:`save_figure` and :func:`or_dash` the plots' common steps; :func:`report_head` the report's
  first line and :func:`rmse` the figure the hybrid rigs report.

Not modelled here: see each rig (no transport latency, arbitration or bus load).

Example (a rig: see :mod:`hil_sim.rigs.van`)::

    class VanRig(VehicleRig):
        messages, mapping, node_name, channel_prefix = ("VAN_IMU", "VAN_CHASSIS"), "van", "van_ecu", "van"
        ...
    result = VanRig("sine_sweep_40kmh_mu0.85").run("models/roll_sideslip.edgebundle", duration_s=10.0)
"""

from __future__ import annotations

import collections
import itertools
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Callable, ClassVar, Iterable, Mapping, Sequence, TypedDict

import numpy as np

from edge.control.loop import wall_clock_exec_us
from edge.drivers.can_units import manifest_units
from edge.errors import EdgeValueError
from hil_sim.clock import SimClock
from hil_sim.faults import Fault, FaultSchedule, fault_schedule
from hil_sim.plants.vehicle import VehiclePlant
from hil_sim.scenarios.dataset import noise_table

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
    the reloader's events, oldest first; ``plot_path`` the PNG written, if any. ``step_wall_s``: the
    wall-clock time each app step took on this CPU (``time.perf_counter``): the loop's own figures
    are on the simulated clock, where a step takes no time.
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
    stale_after_s: float = math.nan
    period_s: float = math.nan
    versions: list[str] = field(default_factory=list)
    reload_events: list[str] = field(default_factory=list)
    step_wall_s: np.ndarray = field(default_factory=lambda: np.zeros(0))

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
                "can": self.can_stats, "loop": str(self.loop),
                "wall_clock_exec_us": wall_clock_exec_us(self.step_wall_s), "plot": self.plot_path}


@dataclass(kw_only=True)
class ManoeuvreResult(CanRigResult):
    """A :class:`VehicleRig`'s result through one manoeuvre (the van and hybrid rigs): ``manoeuvre`` the
    name it was asked by, first in the summary."""

    manoeuvre: str

    def _summary_head(self) -> dict[str, Any]:
        return {"manoeuvre": self.manoeuvre}


@dataclass(kw_only=True)
class CascadeResult(CanRigResult):
    """The result of a cascaded hybrid app (a physical model feeding the network; the hybrid and
    tyre-load rigs): ``physics`` the physical model's estimates, ``sensors`` (N, F) the decoded CAN
    features, ``physics_resets`` how often the physical model restarted (after the app's counters in
    the summary)."""

    physics: np.ndarray
    sensors: np.ndarray
    physics_resets: int = 0

    def _summary_extra(self) -> dict[str, Any]:
        return {"physics_resets": self.physics_resets}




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


def report_head(command: str, what: str, result: CanRigResult, rate_hz: int, model_kind: str = "") -> str:
    """``edge run COMMAND --sim``'s first line: ``what`` ran (the manoeuvre, cycle, track…), the
    cycles at ``rate_hz`` and how many were valid, and the model (``model_kind``, its backend and
    artifact)."""
    return (f"edge run {command} --sim: {what}, {len(result.t_s)} cycles at {rate_hz} Hz, "
            f"{int(result.valid.sum())} valid; {model_kind}{result.backend} {result.artifact}")


def print_report(result: Any, as_json: bool, lines: Callable[[], Iterable[str]]) -> int:
    """Print a rig result for ``edge run X --sim``: its summary as JSON, or ``lines()`` then the loop's
    figures (on the simulated clock: period error and exec are 0 by construction), the app step's
    wall-clock execution time and the plot's path. Returns the exit code 0."""
    if as_json:
        print(json.dumps(result.summary(), indent=2))
    else:
        for line in lines():
            print(line)
        print(f"  loop (simulated clock): {result.loop}")
        wall = wall_clock_exec_us(result.step_wall_s)
        print(f"  wall-clock exec (the app's step on this CPU): mean {wall['mean']:.1f} us p50 {wall['p50']:.1f} us "
              f"p99 {wall['p99']:.1f} us max {wall['max']:.1f} us over {wall['steps']} steps")
        if result.plot_path:
            print(f"  plot: {result.plot_path}")
    sys.stdout.flush()
    return 0


class CanRig:
    """An ``edge_sim`` CAN channel with the vehicle's ECU node on one bus object and an app's bus on
    another; the app and a SlotReader on its slot join with :meth:`attach`.

    ``sensors(t_s)`` gives the ECU the plant's signals (mapping names and units) at a send instant;
    ``messages`` the frames it sends; ``mapping`` the shipped mapping's name
    (:func:`~hil_sim.devices.can_node.vehicle_mapping`) or another mapping's JSON path: a mapping of
    another DBC (a real car's, e.g. ``van_vw_pq.mapping.json``) makes the ECU send that DBC's frames
    carrying the mapped signals instead, encoded in its units from the plant's (``units``: name → the
    plant's unit, the bundle's), at the period of ``messages`` where the DBC has no cycle time, its
    other signals raw 0; ``faults`` the ECU's FaultSchedule.
    ``channel``/``can_root``: the medium (default: a fresh ``<channel_prefix>-<pid>-<n>`` channel under
    the default root). A context manager; :meth:`close` is safe twice.
    """

    def __init__(self, clock: Any, sensors: Callable[[float], dict[str, float]], *, messages: Sequence[str],
                 mapping: str, node_name: str, channel_prefix: str, faults: FaultSchedule,
                 channel: str | None = None, can_root: str | None = None, units: Mapping[str, str] | None = None):
        import can

        from edge.drivers.can_mapping import load_database, load_mapping
        from hil_sim.devices.can_node import MAPPINGS, VirtualCanNode, load_vehicle_db, vehicle_mapping

        self.node_bus = self.app_bus = self.node = self.app = self.reader = None
        self._wire_width = 0
        self.clock = clock
        self.db = own_db = load_vehicle_db()
        self.mapping = vehicle_mapping(mapping) if mapping in MAPPINGS else load_mapping(mapping)
        node_options: dict[str, Any] = {}
        if mapping not in MAPPINGS:  # another vehicle's DBC: its frames carry the plant's signals in its units
            self.db = load_database(self.mapping.dbc, strict=self.mapping.strict)
            period_s = min(own_db.get_message_by_name(m).cycle_time for m in messages) / 1000.0
            entries = [*self.mapping.entries["features"].values(), *self.mapping.entries["targets"].values()]
            messages = tuple(dict.fromkeys(e.message_name for e in entries))
            node_options = {"units": units, "fill_missing": True, "cycle_times_s": dict.fromkeys(messages, period_s)}
        self.channel = channel or f"{channel_prefix}-{os.getpid()}-{next(_channels)}"
        try:
            self.node_bus = can.Bus(interface="edge_sim", channel=self.channel, root=can_root)
            self.app_bus = can.Bus(interface="edge_sim", channel=self.channel, root=can_root)
            self.node = VirtualCanNode(self.node_bus, self.db, sensors, clock, messages=tuple(messages),
                                       signal_map=self.mapping, faults=faults, name=node_name, **node_options)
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
        the cycle's ``wire`` (see :meth:`wire`), ``slot``, ``version`` (the installed version the
        app ran, "" without hot reload) and ``step_wall_s`` (the app step's wall-clock time) are
        appended to the rows. Returns (the loop's stats, rows:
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
            started_s = time.perf_counter()
            out = app.step(tick)
            step_wall_s = time.perf_counter() - started_s
            fields = dict(record(out, tick))
            fields["step_wall_s"] = step_wall_s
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
                "t_s": np.array(rows["t"]), "valid": np.array(rows["valid"], dtype=bool),
                "reasons": list(rows["reason"]),
                "wire": np.array(rows["wire"], dtype=np.float64).reshape(-1, self._wire_width),
                "slot": np.array(rows["slot"], dtype=np.float64).reshape(-1, len(self.reader.fields)),
                "loop": loop_stats, "app_stats": self.app.stats.as_dict(), "can_stats": self.can_stats(),
                "versions": list(rows["version"]), "reload_events": self.reload_events(),
                "step_wall_s": np.array(rows["step_wall_s"], dtype=np.float64),
                "stale_after_s": float(np.max(self.app.source.stale_after_s)), "period_s": 1.0 / self.app.rate_hz}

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



class RigOptions(TypedDict, total=False):
    """The options every CAN rig's run takes beside its own (:meth:`CanRigSpec.run` says what each is)."""

    noise: str | Mapping[str, float] | None
    seed: int
    faults: FaultSchedule | None
    backend: str
    plot: str | os.PathLike | None
    channel: str | None
    can_root: str | None
    at: Sequence[tuple[float, Callable[[Any], Any]]]
    reload_options: Mapping[str, Any] | None
    record: str | os.PathLike | None
    mapping: str | None


class CanRigSpec:
    """One CAN rig: what differs between the rigs; :meth:`run` is the loop they share.

    A subclass sets the class attributes (its ECU and the app's answer) and, in ``__init__``, builds
    its plant and sets :attr:`duration_s`; it implements :meth:`signals_at`, :meth:`open_app`,
    :meth:`record`, :meth:`result`, :meth:`plot`, :meth:`report_lines` and :meth:`from_args`, and may
    take over :meth:`attach` (a plant on the clock's ticks), :meth:`load_models` and
    :attr:`before_step`. An object is one run: its plant moves on as the run goes.
    """

    #: The frames the ECU sends, the shipped mapping's name, the ECU node's name, the channel's prefix.
    messages: ClassVar[tuple[str, ...]] = ()
    #: The frames it sends beside them carrying the plant's truth, as a test vehicle's reference sensors
    #: would: the mapping's ``targets``, what a recording of the run trains a recipe on (``--from-log``).
    reference_messages: ClassVar[tuple[str, ...]] = ()
    mapping: ClassVar[str] = ""
    node_name: ClassVar[str] = ""
    channel_prefix: ClassVar[str] = ""
    #: The app's answer frame and its signals recorded each cycle (:attr:`CanRigResult.wire`).
    answer_message: ClassVar[str] = ""
    answer_signals: ClassVar[tuple[str, ...]] = ()
    #: The ECU frame ``--frame-loss`` drops.
    lost_message: ClassVar[str] = ""
    #: The sensor noise ``noise="default"`` means (the training set's; signal name → std).
    default_noise: ClassVar[Mapping[str, float]] = {}
    #: Whether the bundle may be a flash target directory (the app then hot-reloads from it).
    hot_reload: ClassVar[bool] = True
    #: The default :meth:`open_app`'s ``open_X(model, bus, mapping, *, db, clock, ...)`` (a staticmethod).
    app_opener: ClassVar[Callable[..., Any]]
    #: ``before_step(app, t_s)``, called before each app cycle, or None.
    before_step: Callable[[Any, float], Any] | None = None
    #: The run's length when :meth:`run` is given none, simulated seconds.
    duration_s: float

    # ---- what a rig provides ---------------------------------------------------------------------
    def attach(self, clock: SimClock) -> None:
        """Put the plant on the clock's ticks (default: nothing, the plant advances on demand)."""

    def signals_at(self, t_s: float) -> dict[str, float]:
        """The plant's signals at ``t_s`` (mapping names and units), the plant brought there first: a
        frame carries the plant's state at its send instant."""
        raise NotImplementedError

    def load_models(self, bundle: Any, backend: str) -> tuple[Any, tuple]:
        """(what :meth:`open_app` takes, the models loaded here: the run closes them)."""
        model, loaded = load_rig_model(bundle, backend, allow_target_dir=self.hot_reload)
        return model, (loaded,) if loaded is not None else ()

    def open_app(self, model: Any, rig: CanRig, *, backend: str, reload_options: dict[str, Any]) -> Any:
        """The device app on ``rig.app_bus`` (``rig.mapping``, ``rig.db``, ``rig.clock``). Default:
        :attr:`app_opener`'s, handed the backend and the reload options too when the rig hot-reloads
        (the app then loads what is flashed itself)."""
        reload = {"backend": backend, "reload_options": reload_options} if self.hot_reload else {}
        return self.app_opener(model, rig.app_bus, rig.mapping, db=rig.db, clock=rig.clock, **reload)

    def record(self, out: Any, tick: Any) -> Mapping[str, Any]:
        """One cycle's fields from the app's output and the plant: ``t``, ``valid``, ``reason`` and the rig's own."""
        raise NotImplementedError

    def result(self, app: Any, rows: Mapping[str, list], common: dict[str, Any]) -> CanRigResult:
        """The rig's result from the rows of :meth:`record` and :meth:`CanRig.result_fields`' ``common``."""
        raise NotImplementedError

    def plot(self, result: Any, path: str | os.PathLike) -> str:
        """Write the run's PNG to ``path``; returns the path."""
        raise NotImplementedError

    def report_lines(self, result: Any) -> Iterable[str]:
        """The lines ``edge run X --sim`` prints before the loop's figures."""
        raise NotImplementedError

    @classmethod
    def from_args(cls, args: Any) -> "CanRigSpec":
        """The rig of ``edge run X --sim``'s own options (the manoeuvre, scenario, track…)."""
        raise NotImplementedError

    # ---- the run every rig shares ----------------------------------------------------------------
    def run(self, bundle: Any, *, duration_s: float | None = None, noise: str | Mapping[str, float] | None = "default",
            seed: int = 7, faults: FaultSchedule | None = None, backend: str = "auto",
            plot: str | os.PathLike | None = None, channel: str | None = None, can_root: str | None = None,
            at: Sequence[tuple[float, Callable[[Any], Any]]] = (),
            reload_options: Mapping[str, Any] | None = None, record: str | os.PathLike | None = None,
            mapping: str | None = None) -> Any:
        """Run the app against the plant in lockstep on a fresh SimClock for ``duration_s`` simulated
        seconds (default :attr:`duration_s`). ``bundle``: a path or a loaded ``edge.runtime`` model
        (or, with :attr:`hot_reload`, a flash target directory: the app then hot-reloads what is
        flashed there, ``reload_options`` for its ModelReloader). ``noise``: None, "default"
        (:attr:`default_noise`) or signal → std; ``seed`` seeds the noise and, without ``faults`` (the
        ECU's FaultSchedule), the fault draws. ``at``: ``(t_s, callable)`` pairs, each called once
        with the app when the simulated time reaches ``t_s`` (the clock stands still while it runs),
        e.g. a flash. ``channel``/``can_root``: the ``edge_sim`` medium (default: a fresh channel
        under the default root). ``plot``: a PNG path. ``record``: a directory to record the run into
        (:mod:`edge.record`: the app's CAN frames, cycles and summary, as ``edge run X --record`` does on a
        device). ``mapping``: another mapping's JSON path (default: the rig's shipped one; :class:`CanRig`
        says how the ECU then encodes; the bundle must be a path or a loaded model, whose units the ECU
        encodes from). Returns the rig's :class:`CanRigResult`."""
        if record is not None and mapping is not None:
            # A recording carries one mapping and one DBC (the rig's own) so that it replays on its own; a
            # foreign mapping may name several DBCs, which the recording format does not carry yet.
            raise EdgeValueError(f"{type(self).__name__}: record= with another mapping ({mapping}) is not supported: "
                                 "record on the rig's own mapping, or record the device's bus with `edge record`")
        if reload_options and not self.hot_reload:
            raise EdgeValueError(f"{type(self).__name__} has no hot reload: reload_options are for a flash target "
                                 "directory")
        clock = SimClock()
        self.attach(clock)
        sensors = noisy_sensors(self.signals_at, noise_table(noise, self.default_noise), np.random.default_rng(seed))
        faults = faults if faults is not None else FaultSchedule(seed=seed)
        model, loaded = self.load_models(bundle, backend)
        recorder = None
        try:
            units = manifest_units(model) if getattr(model, "manifest", None) is not None else None
            with CanRig(clock, sensors, messages=self.messages + self.reference_messages,
                        mapping=mapping or self.mapping, node_name=self.node_name,
                        channel_prefix=self.channel_prefix, faults=faults, channel=channel, can_root=can_root,
                        units=units) as rig:
                if record is not None:
                    recorder = self._start_recording(record, rig, bundle)
                app = rig.attach(self.open_app(model, rig, backend=backend, reload_options=dict(reload_options or {})))
                if recorder is not None:
                    app.step = recorder.recording_step(app)   # the rig's loop calls app.step: now recorded
                duration_s = self.duration_s if duration_s is None else duration_s
                loop_stats, rows = rig.run(duration_s, self.record, self.answer_message, self.answer_signals, at=at,
                                           before_step=self.before_step)
                result = self.result(app, rows, rig.result_fields(loop_stats, rows))
                if recorder is not None:
                    recorder.message("/summary", clock.now(), {"loop": str(loop_stats), **app.summary()})
        finally:
            for m in loaded:
                m.close()
            if recorder is not None:
                recorder.close()
        if plot is not None:
            result.plot_path = str(self.plot(result, plot))
        return result

    def _start_recording(self, directory: str | os.PathLike, rig: CanRig, bundle: Any) -> Any:
        """A Recorder into ``directory`` carrying the rig's mapping and DBC; the app's bus becomes its tap."""
        from edge.record import Recorder, RecordingBus, recording_attachments
        from hil_sim.devices.can_node import MAPPINGS, VEHICLES_DBC

        recorder = Recorder(directory, metadata={"app": self.channel_prefix, "source": f"hil_sim {type(self).__name__}",
                                                 "bundle": bundle if isinstance(bundle, (str, os.PathLike)) else ""},
                            attachments=recording_attachments(MAPPINGS[self.mapping], VEHICLES_DBC))
        rig.app_bus = RecordingBus(rig.app_bus, recorder, rig.clock)
        return recorder

    @classmethod
    def run_from_args(cls, args: Any) -> int:
        """``edge run X --sim``: the rig of the command line's options (:meth:`from_args`, the bundle,
        ``--duration``, ``--frame-loss`` of :attr:`lost_message`, ``--backend``, ``--plot``), its
        figures printed (``--json``: the summary). Returns the exit code 0."""
        rig, result = cls.simulate_from_args(args, lambda rig, result: (rig, result))
        return print_report(result, args.json, lambda: rig.report_lines(result))

    @classmethod
    def simulate_from_args(cls, args: Any, inspect: Callable[[Any, Any], Any]) -> Any:
        """The run of ``edge run X --sim`` (:meth:`run_from_args`) without the printing: the rig of the
        options, ``--frame-loss`` and every ``--fault`` (:func:`hil_sim.faults.parse_fault`, CAN
        kinds targeting :attr:`lost_message` or, ``bus_off``, the ECU) on one schedule seeded
        ``--seed``; returns ``inspect(rig, result)``."""
        seed, mapping = getattr(args, "seed", 7), getattr(args, "mapping", None)
        lost = frame_loss_faults(args.frame_loss, target=cls.lost_message_under(mapping), seed=seed).faults
        faults = fault_schedule(getattr(args, "fault", None), cls.fault_targets(mapping), seed, extra=lost)
        rig = cls.from_args(args)
        result = rig.run(args.bundle, duration_s=args.duration, faults=faults, backend=args.backend, plot=args.plot,
                         seed=seed, record=getattr(args, "record", None), mapping=mapping)
        return inspect(rig, result)

    @classmethod
    def fault_targets(cls, mapping: str | None = None) -> dict[str, str | None]:
        """The fault devices this rig has → the default target of their faults (``--fault``), under
        ``mapping`` (another mapping's JSON path; default the rig's own)."""
        return {"can": cls.lost_message_under(mapping), "bus_off": cls.node_name}

    @classmethod
    def lost_message_under(cls, mapping: str | None) -> str:
        """The message CAN faults drop by default: :attr:`lost_message`, or under another mapping (a
        JSON path) the message of its DBC that carries the first feature :attr:`lost_message` carries
        in the rig's own mapping (on ``van_vw_pq.mapping.json``: ``VAN_IMU``'s ``ax_mps2`` is ``Bremse_8``)."""
        if mapping is None:
            return cls.lost_message
        from edge.drivers.can_mapping import load_mapping
        from hil_sim.devices.can_node import vehicle_mapping

        own, other = vehicle_mapping(cls.mapping).entries["features"], load_mapping(mapping).entries["features"]
        for name, entry in own.items():
            if entry.message_name == cls.lost_message and name in other:
                return other[name].message_name
        raise EdgeValueError(f"mapping {mapping} maps none of the features {cls.lost_message} carries in the "
                             f"{cls.mapping} mapping ({', '.join(n for n, e in own.items() if e.message_name == cls.lost_message)}); "
                             "name the message to drop: --fault can_frame_loss:ONSET:DURATION:P:MESSAGE")


class VehicleRig(CanRigSpec):
    """A rig whose plant is a :class:`~hil_sim.plants.vehicle.VehiclePlant` driven through one
    manoeuvre of batch 1 (the van, hybrid and traction rigs): :attr:`manoeuvre` the Manoeuvre,
    :attr:`manoeuvre_name` the name it was asked by (its own name when given as a Manoeuvre)."""

    def __init__(self, manoeuvre: Any, name: str | None = None):
        if manoeuvre.batch != 1:
            raise EdgeValueError(f"the HIL rig drives one vehicle; manoeuvre {manoeuvre.name!r} has a batch of "
                                 f"{manoeuvre.batch}")
        self.manoeuvre = m = manoeuvre
        self.manoeuvre_name = m.name if name is None else name
        self.duration_s = m.duration_s
        self.plant = VehiclePlant(m.vehicle, road=m.road, initial_speed_mps=float(np.ravel(m.initial_speed_mps)[0]),
                                  driver=m.driver, control_period_s=0.01)

    @classmethod
    def from_args(cls, args: Any) -> "VehicleRig":
        """``edge run X --sim --manoeuvre NAME --vehicle NAME`` (a rig whose options differ overrides this)."""
        return cls(args.manoeuvre, vehicle=args.vehicle)

    def attach(self, clock: SimClock) -> None:
        self.plant.attach(clock)

    def signals_at(self, t_s: float) -> dict[str, float]:
        # Step the plant to the send instant first (its own ticker at that instant then has nothing left to do).
        self.plant.advance_to(t_s)
        return self.plant.signals(t_s)


def rows_array(rows: Mapping[str, list], key: str, columns: int | None = None, dtype: Any = np.float64) -> np.ndarray:
    """The cycles' ``key`` values as an array: (N,) without ``columns``, else (N, ``columns``)
    (``-1``: as many as each cycle recorded)."""
    values = np.array(rows[key], dtype=dtype)
    if columns is None:
        return values
    return values.reshape(len(rows[key]), -1) if columns == -1 else values.reshape(-1, columns)


def rmse(estimate: np.ndarray, truth: np.ndarray) -> float | None:
    """The root-mean-square error of ``estimate`` against ``truth`` (None when there are no samples)."""
    return float(np.sqrt(np.mean((estimate - truth) ** 2))) if len(estimate) else None


def valid_fraction(valid: np.ndarray) -> float:
    """The fraction of the cycles that were valid (0 for none)."""
    return float(valid.mean()) if len(valid) else 0.0


def or_dash(value: float | None, spec: str = ".4f", unit: str = "") -> str:
    """A figure for a title or a report line: ``value`` formatted with ``spec`` and ``unit``, "-" when None."""
    return "-" if value is None else f"{value:{spec}}{unit}"


def pyplot() -> Any:
    """matplotlib's pyplot on the Agg backend (files only, no display)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def shade_invalid(ax: Any, t_s: np.ndarray, valid: np.ndarray, *, color: str = "grey", alpha: float = 0.15,
                  step: str = "mid", label: str | None = "estimate invalid") -> None:
    """Shade ``ax``'s full height over the invalid cycles (nothing when every cycle was valid)."""
    if (~valid).any():
        ax.fill_between(t_s, 0, 1, where=~valid, transform=ax.get_xaxis_transform(), color=color, alpha=alpha,
                        step=step, label=label)


def finish_figure(fig: Any, axes: Any, path: str | os.PathLike, title: str, *, title_size: int = 10) -> str:
    """Every rig plot's last steps: a grid on each of ``axes`` and a legend on each that has labelled
    artists and no legend yet, "time [s]" under the last, ``title`` over the figure, then
    :func:`save_figure`."""
    axes = list(np.atleast_1d(axes))
    for ax in axes:
        ax.grid(alpha=0.3)
        if ax.get_legend() is None and ax.get_legend_handles_labels()[0]:
            ax.legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(title, fontsize=title_size)
    return save_figure(fig, path)


def save_figure(fig: Any, path: str | os.PathLike) -> str:
    """Lay ``fig`` out, write it to ``path`` as a PNG (110 dpi), close it; returns the path."""
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    pyplot().close(fig)
    return str(path)
