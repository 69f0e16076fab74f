"""``edge run APP``: start one of the wired pipelines, on the device or (``--sim``) on the HIL simulator.

Each app's command lives in the ``edge`` command's face (``edge.cli``) and has ``add_arguments(parser)``
and ``run(args) -> int`` (the same protocol as the ``edge`` subcommands): the balancer's is the module
:mod:`edge.cli.balancer_cmd`, the five CAN apps' (van, ev-brake, hybrid, tyre-load, traction) are
:class:`~edge.cli.can_cmd.CanCommand` descriptions in :mod:`edge.cli.can_cmd`. This module only
dispatches. Only the face reaches ``hil_sim``, lazily and only for ``--sim``: ``edge.apps`` never
imports it.

Example::

    edge run balancer --sim                  # the main job: the camera-balanced robot on the HIL
    edge run van --sim --plot van.png        # the van's roll + sideslip estimator against the plant
    edge run ev-brake --sim                  # the EV's brake-pressure estimator on a held-out drive cycle
    edge run balancer --help                 # one app's options
"""

from __future__ import annotations

import argparse
import importlib
from typing import Any

# name -> (command, one-line help): a command module, or "module:NAME" for an object in it. Add an app here.
APPS: dict[str, tuple[str, str]] = {
    "balancer": ("edge.cli.balancer_cmd",
                 "the camera-balanced two-wheeled robot (S5): CNN angle -> cascade PID -> L298N"),
    "van": ("edge.cli.can_cmd:VAN", "the van's roll + sideslip estimator (S1) on CAN at 50 Hz"),
    "ev-brake": ("edge.cli.can_cmd:EV_BRAKE", "the EV's sensorless brake-pressure estimator (S3) on CAN at 100 Hz"),
    "hybrid": ("edge.cli.can_cmd:HYBRID",
               "the cascaded hybrid sideslip + yaw-rate estimator (S4): physics -> LSTM on CAN at 100 Hz"),
    "tyre-load": ("edge.cli.can_cmd:TYRE_LOAD",
                  "the cascaded hybrid front-left tyre-load estimator (S4): quarter car -> LSTM on CAN at 100 Hz"),
    "traction": ("edge.cli.can_cmd:TRACTION", "the Formula-Student traction-loss detector (S2): GRU on CAN at 20 Hz"),
}


def app_command(target: str) -> Any:
    """The command an :data:`APPS` entry names: the module, or the object ``NAME`` of ``module:NAME``."""
    module, _, name = target.partition(":")
    command = importlib.import_module(module)
    return getattr(command, name) if name else command


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="app", metavar="APP", required=True)
    for name, (target, help_text) in APPS.items():
        app_parser = sub.add_parser(name, help=help_text, description=help_text)
        app_command(target).add_arguments(app_parser)


def run(args: argparse.Namespace) -> int:
    return app_command(APPS[args.app][0]).run(args)
