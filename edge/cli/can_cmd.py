"""``edge run van | ev-brake | hybrid | tyre-load | traction``: the CAN apps' commands.

Every CAN app's command is one machine: a bundle (or a flash target directory: hot reload), the bus, a
mapping and a slot on a device, or with ``--sim`` the app's lockstep HIL rig. A :class:`CanCommand`
describes one app (its module and opener in ``edge.apps``, its rig in ``hil_sim.rigs``, the shipped
mapping ``--sim`` uses, the ECU frame ``--frame-loss`` drops, what ``--plot`` draws and the app's own
options); ``edge.cli.run_cmd.APPS`` names the five below. The rig module is imported only for
``--sim``, so a device never needs ``hil_sim``: the face is the one place that reaches it.

Example::

    edge run van --sim --plot van.png                     # the van's estimator against the plant
    edge run ev-brake --mapping ev.mapping.json --channel can1 models/brake_pressure.edgebundle
"""

from __future__ import annotations

import argparse
import functools
import importlib
import json
import sys
from dataclasses import dataclass
from typing import Any, Callable

from edge.cli.arguments import BACKEND_HELP, backend_name, positive_seconds
from edge.errors import EdgeValueError

#: An option of one app: (its flags, ``add_argument``'s keywords).
Option = tuple[tuple[str, ...], dict[str, Any]]


@dataclass(frozen=True)
class CanCommand:
    """One CAN app's ``edge run NAME``. ``app``: its module in ``edge.apps`` (with ``DEFAULT_BUNDLE``)
    and ``opener`` the name of its ``open_X(bundle, bus, mapping, **options)`` there; ``rig``: the
    ``hil_sim.rigs`` module whose ``run_from_args(args)`` runs ``--sim`` (``rig_note`` follows its
    name in the help); ``mapping``: the shipped mapping ``--sim`` uses; ``lost_message``: the ECU
    frame ``--frame-loss`` drops; ``plot``: what ``--plot`` draws; ``options``: the app's own, after
    the shared ones; ``opener_options``: those of them the opener takes too (on a device)."""

    name: str
    app: str
    opener: str
    rig: str
    mapping: str
    lost_message: str
    plot: str
    rig_note: str = ""
    options: tuple[Option, ...] = ()
    opener_options: tuple[str, ...] = ()

    @property
    def command(self) -> str:
        return f"edge run {self.name}"

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        """The options every CAN app's command has, then the app's own. The bundle's help says why
        the default is the one it is when the app's module says (``DEFAULT_BUNDLE_WHY``)."""
        app = importlib.import_module(self.app)
        default_bundle, why = app.DEFAULT_BUNDLE, getattr(app, "DEFAULT_BUNDLE_WHY", "")
        rig = f"{self.rig}: {self.rig_note}" if self.rig_note else self.rig
        parser.add_argument("bundle", nargs="?", default=default_bundle,
                            help=f"the estimator bundle (default {default_bundle}"
                                 + (f": {why}".replace("%", "%%") if why else "")   # argparse expands % in help
                                 + "), or a flash target directory: then a newly flashed model takes over between "
                                   "cycles (hot reload)")
        parser.add_argument("--sim", action="store_true",
                            help=f"run against the HIL ({rig}): plant, virtual ECU, edge_sim CAN")
        parser.add_argument("--mapping", help="CAN mapping JSON (features, outputs, dbc); --sim uses the shipped "
                                              f"{self.mapping} mapping unless given (one of another DBC: the virtual "
                                              "ECU sends that DBC's frames in its units)")
        parser.add_argument("--dbc", help="DBC file (default: the one the mapping names)")
        parser.add_argument("--no-strict", action="store_true",
                            help="load the DBC without cantools' strict checks (overlapping signals, signals past "
                                 "the message's end) and list what that ignored; also \"strict\": false in the mapping")
        parser.add_argument("--interface", default="socketcan", help="python-can interface (default socketcan)")
        parser.add_argument("--channel", default="can0", help="CAN channel (default can0)")
        parser.add_argument("--backend", default="auto", type=backend_name, help=BACKEND_HELP)
        parser.add_argument("--precision", choices=("fp32", "int8"), default=None,
                            help="the artifact's precision (default: per backend, INT8 for tflite, FP32 for onnx)")
        parser.add_argument("--duration", type=positive_seconds, default=None,
                            help="seconds to run (default: until Ctrl-C; --sim: the scenario)")
        parser.add_argument("--slot", default=None,
                            help="shared-memory slot name for the estimate (default: a fresh name, printed)")
        parser.add_argument("--json", action="store_true", help="print the result as JSON")
        parser.add_argument("--frame-loss", default=None, metavar="ONSET:DURATION[:P]",
                            help=f"--sim: drop {self.lost_message} frames (under --mapping: the frames carrying its "
                                 "features) from ONSET s for DURATION s with probability P (default 1)")
        parser.add_argument("--fault", action="append", default=None, metavar="KIND:ONSET:DURATION[:MAG[:TARGET]]",
                            help="--sim: inject a hil_sim.faults fault on the ECU's CAN side (can_frame_loss, "
                                 f"can_delay, bus_off; default target {self.lost_message} for the first two, the ECU "
                                 "for bus_off); repeatable")
        parser.add_argument("--seed", type=int, default=7,
                            help="--sim: seed of the ECU's sensor noise and the faults' random draws (default 7)")
        parser.add_argument("--plot", default=None, help=f"--sim: write {self.plot} to this PNG")
        parser.add_argument("--record", default=None, metavar="DIR",
                            help="record the run into DIR (CAN frames in BLF, each cycle's estimate and loop "
                                 "figures in MCAP; `edge replay DIR --app ...` replays it), on a device or --sim")
        for flags, keywords in self.options:
            parser.add_argument(*flags, **keywords)

    def run(self, args: argparse.Namespace) -> int:
        """With ``--sim`` the rig's ``run_from_args`` (``hil_sim`` imported only then), else
        :func:`run_on_can`. ``--precision`` joins ``--backend`` as ``edge.runtime.load`` reads it
        (``tflite`` + ``fp32`` → ``tflite-fp32``)."""
        if getattr(args, "precision", None):
            from edge.runtime import split_backend

            args.backend = "-".join(split_backend(args.backend, args.precision))
        if args.sim:
            return importlib.import_module(self.rig).run_from_args(args)
        opener = getattr(importlib.import_module(self.app), self.opener)
        if self.opener_options:
            opener = functools.partial(opener, **{name: getattr(args, name) for name in self.opener_options})
        return run_on_can(args, opener, self.command)


    def simulate(self, args: argparse.Namespace, inspect: Callable[[Any, Any], Any]) -> Any:
        """``edge run NAME --sim`` without the printing: the rig of ``args`` run once, then
        ``inspect(rig, result)``'s answer (what ``edge campaign`` judges every run by)."""
        return importlib.import_module(self.rig).simulate_from_args(args, inspect)


def run_on_can(args: argparse.Namespace, opener: Callable[..., Any], command: str) -> int:
    """The device side of a CAN app's command: open the bus, run the app built by
    ``opener(bundle, bus, mapping, db=, backend=, slot_name=)`` until the duration or Ctrl-C, print
    its figures."""
    if not args.mapping:
        raise EdgeValueError(f"{command}: --mapping is required on a device (the JSON that maps your DBC's signals "
                             "to the model's features)")
    from edge.drivers.can_mapping import strict_problems
    from edge.drivers.can_source import load_database, load_mapping, open_can_bus

    mapping = load_mapping(args.mapping)
    mapping.strict = mapping.strict and not getattr(args, "no_strict", False)
    dbc = args.dbc or mapping.dbc
    db = load_database(dbc, strict=mapping.strict) if dbc else None
    ignored = strict_problems(db) if db is not None and not mapping.strict else []
    if ignored:
        print(f"{command}: the DBC was loaded non-strictly; it ignored {len(ignored)} problems:\n  "
              + "\n  ".join(ignored), file=sys.stderr)
    bus = open_can_bus(args.interface, args.channel)
    recorder = None
    try:
        app_bus, clock = bus, None
        if getattr(args, "record", None):
            recorder, app_bus, clock = start_device_recording(args, bus, command)
        with opener(args.bundle, app_bus, mapping, db=db, backend=args.backend, slot_name=args.slot,
                    **({"clock": clock} if clock is not None else {})) as app:
            print(f"{command}: {app.model.selection.backend} {app.model.selection.artifact} at {app.rate_hz:g} Hz; "
                  f"estimate slot {app.writer.name!r}"
                  + (f"; hot reload from {args.bundle} (running {app.reloader.version})" if app.reloader is not None
                     else ""),
                  file=sys.stderr, flush=True)
            loop_stats = app.run(duration_s=args.duration,
                                 step=recorder.recording_step(app) if recorder is not None else None)
            result = {"loop": str(loop_stats), **app.summary()}
            if recorder is not None:
                recorder.message("/summary", app.clock.now(), result)
    finally:
        bus.shutdown()
        if recorder is not None:
            recorder.close()
    if recorder is not None:
        result["recording"] = {"directory": args.record, **recorder.stats()}
    print(json.dumps(result, indent=2) if args.json else "\n".join(str(v) for v in result.values()))
    return 0


def start_device_recording(args: argparse.Namespace, bus: Any, command: str) -> tuple[Any, Any, Any]:
    """(Recorder into ``args.record``, the bus tap the app gets, the clock both use) for a device run;
    the recording carries the mapping and the DBC so it replays on its own."""
    from edge.clock import MonotonicClock
    from edge.drivers.can_source import load_mapping
    from edge.record import Recorder, RecordingBus, recording_attachments

    mapping = load_mapping(args.mapping)
    recorder = Recorder(args.record, metadata={"app": command.split()[-1], "bundle": args.bundle,
                                               "source": f"{args.interface}:{args.channel}"},
                        attachments=recording_attachments(args.mapping, args.dbc or mapping.dbc))
    clock = MonotonicClock()
    return recorder, RecordingBus(bus, recorder, clock), clock


def _manoeuvre(default: str) -> Option:
    return ("--manoeuvre",), {"default": default, "help": "--sim: the held-out manoeuvre to drive"}


#: ``--vehicle``: the simulated plant of the van and hybrid rigs (hil_sim.scenarios.vehicle_family.vehicle_named).
VEHICLE_OPTION: Option = (("--vehicle",), {"default": "VAN", "help": "--sim: the vehicle that drives the manoeuvre: "
                                           "VAN (default), nominal, a held-out vehicle (heavy_high_van, "
                                           "light_city_car, soft_tyre_suv, sports_saloon) or family:SEED"})


VAN = CanCommand("van", "edge.apps.van_estimator", "open_van_estimator", "hil_sim.rigs.van", "van", "VAN_IMU",
                 "true vs estimated roll and sideslip",
                 options=(_manoeuvre("sine_sweep_40kmh_mu0.85"), VEHICLE_OPTION,
                          (("--no-sideslip-fallback",), {"dest": "sideslip_fallback", "action": "store_false",
                                                         "default": None,
                                                         "help": "publish the network's sideslip always, never the "
                                                                 "Kalman filter's where its innovations are small"})),
                 opener_options=("sideslip_fallback",))
EV_BRAKE = CanCommand(
    "ev-brake", "edge.apps.brake_estimator", "open_brake_estimator", "hil_sim.rigs.ev_brake", "ev_dyno", "EV_DRIVE",
    "true vs estimated pressure", rig_note="EV on the dyno",
    options=((("--cycle-seed",), {"type": int, "default": None, "help": "--sim: seed of the random drive cycle "
                                  "(default: the recipe's first held-out cycle)"}),))
HYBRID = CanCommand("hybrid", "edge.apps.hybrid_estimator", "open_hybrid_estimator", "hil_sim.rigs.hybrid", "hybrid",
                    "HYBRID_IMU", "true vs physics vs hybrid sideslip and yaw rate",
                    options=(_manoeuvre("iso_dlc_90kmh"), VEHICLE_OPTION))
TYRE_LOAD = CanCommand(
    "tyre-load", "edge.apps.tyre_load_estimator", "open_tyre_load_estimator", "hil_sim.rigs.tyre_load", "tyre_load",
    "CORNER_FL_SUSPENSION", "true vs quarter-car vs hybrid tyre load",
    options=((("--speed-kmh",), {"type": float, "default": 6.0,
                                 "help": "--sim: the car's speed over the bumps (default 6, seed 003's test)"}),
             (("--bumps-cm",), {"default": "1,7,5", "help": "--sim: the bump heights in cm, comma-separated "
                                "(default 1,7,5: seed 003's test track)"})))
TRACTION = CanCommand(
    "traction", "edge.apps.traction_detector", "open_traction_detector", "hil_sim.rigs.traction", "formula_student",
    "FS_WHEEL_SPEEDS", "the slip, the state and the probabilities", rig_note="FS plant",
    options=((("--stage2",), {"default": None, "help": "two-stage only: the stage-2 bundle (default: the one the "
                              "stage-1 bundle names, beside it; required with a flash target directory of a stage 1)"}),
             (("--threshold",), {"type": float, "default": None,
                                 "help": "two-stage only: stage 1's P(EVENT) threshold (default: the bundle's tuned "
                                         "one)"}),
             (("--scenario",), {"default": "powerover",
                                "help": "--sim: standstill | lockup | powerover | liftoff | understeer"})),
    opener_options=("stage2", "threshold"))
