"""``edge run APP``: start one of the wired pipelines, on the device or (``--sim``) on the HIL simulator.

Each app's command is a module of the ``edge`` command's face (``edge.cli``) with
``add_arguments(parser)`` and ``run(args) -> int`` (the same protocol as the ``edge`` subcommands);
this module only dispatches. Only the face reaches ``hil_sim``, lazily and only for ``--sim``:
``edge.apps`` never imports it.

Example::

    edge run balancer --sim                  # the main job: the camera-balanced robot on the HIL
    edge run van --sim --plot van.png        # the van's roll + sideslip estimator against the plant
    edge run ev-brake --sim                  # the EV's brake-pressure estimator on a held-out drive cycle
    edge run balancer --help                 # one app's options
"""

from __future__ import annotations

import argparse
import importlib

# name -> (module, one-line help). Add an app here with its own command module.
APPS: dict[str, tuple[str, str]] = {
    "balancer": ("edge.cli.balancer_cmd", "the camera-balanced two-wheeled robot (S5): CNN angle -> cascade PID -> L298N"),
    "van": ("edge.apps.van_estimator", "the van's roll + sideslip estimator (S1) on CAN at 50 Hz"),
    "ev-brake": ("edge.apps.brake_estimator", "the EV's sensorless brake-pressure estimator (S3) on CAN at 100 Hz"),
    "hybrid": ("edge.apps.hybrid_estimator", "the cascaded hybrid sideslip + yaw-rate estimator (S4): physics -> LSTM on CAN at 100 Hz"),
    "tyre-load": ("edge.apps.tyre_load_estimator", "the cascaded hybrid front-left tyre-load estimator (S4): quarter car -> LSTM on CAN at 100 Hz"),
    "traction": ("edge.apps.traction_detector", "the Formula-Student traction-loss detector (S2): GRU on CAN at 20 Hz"),
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="app", metavar="APP", required=True)
    for name, (module, help_text) in APPS.items():
        app_parser = sub.add_parser(name, help=help_text, description=help_text)
        importlib.import_module(module).add_arguments(app_parser)


def run(args: argparse.Namespace) -> int:
    return importlib.import_module(APPS[args.app][0]).run(args)
