"""``edge replay LOG --app APP``: a recording or a CAN log through the same app code, in lockstep.

LOG is a directory from ``edge record`` / ``edge run APP --record DIR`` (it carries its mapping and
DBC; each cycle gets exactly the frames its live poll received) or any CAN log ``can.LogReader`` reads
(candump ``.log``, ``.asc``, ``.blf``, ``.trc``: give ``--mapping``; cycles at the model's rate from the
log's timestamps). ``--app balancer`` replays ``edge run balancer --record DIR``'s recording: its frames
and IMU samples through the same inference and control code (:mod:`edge.record.balancer_replay`). Prints the report ``edge run APP --sim`` prints, with the errors against the
mapping's ``targets`` where they name an output, and for a recording how many cycles replayed
bit-identical to the live run (:mod:`edge.record.replay`).

Example::

    edge run van --sim --record rec/            # record a HIL run
    edge replay rec/ --app van                  # replay it: "150/150 cycles bit-identical"
    edge replay drive.asc --app van --mapping my_van.mapping.json --dbc my_car.dbc
    edge run balancer --sim --duration 5 --record bal/ && edge replay bal/ --app balancer
"""

from __future__ import annotations

import argparse
import functools
import importlib
import json
import sys

from edge.cli.arguments import BACKEND_HELP, backend_name
from edge.errors import EdgeValueError

#: ``--app`` name → the CAN command in :mod:`edge.cli.can_cmd` whose app replays.
CAN_APPS = {"van": "VAN", "traction": "TRACTION", "ev-brake": "EV_BRAKE", "hybrid": "HYBRID", "tyre-load": "TYRE_LOAD"}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("log", help="a recording directory (edge record / --record) or a CAN log file (.log .asc .blf .trc)")
    p.add_argument("--app", required=True, choices=(*CAN_APPS, "balancer"), help="the app to replay through")
    p.add_argument("--bundle", default=None, help="the model (default: the app's shipped bundle)")
    p.add_argument("--mapping", default=None, help="CAN mapping JSON (default: the one the recording carries)")
    p.add_argument("--dbc", default=None, help="DBC file (default: the recording's, else the mapping's)")
    p.add_argument("--backend", default="auto", type=backend_name, help=BACKEND_HELP)
    p.add_argument("--stage2", default=None, help="traction, two-stage only: the stage-2 bundle")
    p.add_argument("--threshold", type=float, default=None, help="traction, two-stage only: stage 1's threshold")
    p.add_argument("--json", action="store_true", help="print the result as JSON")


def run(args: argparse.Namespace) -> int:
    from edge.record import open_log, replay_can_app

    if args.app == "balancer":
        return _replay_balancer(args)
    command = getattr(importlib.import_module("edge.cli.can_cmd"), CAN_APPS[args.app])
    app_module = importlib.import_module(command.app)
    opener = getattr(app_module, command.opener)
    if command.opener_options:
        opener = functools.partial(opener, **{name: getattr(args, name) for name in command.opener_options})
    recording = open_log(args.log)
    result = replay_can_app(opener, args.bundle or app_module.DEFAULT_BUNDLE, recording, mapping=args.mapping,
                            dbc=args.dbc, backend=args.backend)
    if args.json:
        print(json.dumps(result.summary(), indent=2))
    else:
        print("\n".join(result.report_lines(args.app)))
        if recording.unfinished:
            print(f"  ({recording.unfinished} unfinished chunk skipped: the recording was cut off while writing it)")
    sys.stdout.flush()
    return 0


def _replay_balancer(args: argparse.Namespace) -> int:
    from edge.record.balancer_replay import replay_balancer

    if args.mapping or args.dbc or args.stage2 or args.threshold is not None:
        raise EdgeValueError("edge replay --app balancer takes a recording directory and optionally --bundle and "
                             "--backend; --mapping, --dbc, --stage2 and --threshold are for the CAN apps")
    result = replay_balancer(args.log, bundle=args.bundle, backend=None if args.backend == "auto" else args.backend)
    if args.json:
        print(json.dumps(result.summary(), indent=2))
    else:
        print("\n".join(result.report_lines()))
    sys.stdout.flush()
    return 0
