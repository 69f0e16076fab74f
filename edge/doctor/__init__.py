"""``edge doctor``: is this machine ready to run edge? Each item OK / warn / fail, with the fix.

Sections: platform (Pi model from the device tree, CPU, governor, temperature and throttling, OS,
Python, numpy), inference backends (ai-edge-litert, tflite-runtime and its numpy < 2 need, onnxruntime,
pycoral's Python limits), EdgeTPU (libedgetpu, the Coral's USB ids 1a6e:089a before its firmware is
loaded and 18d1:9302 after, PCIe /dev/apex_0, udev rules, plugdev), I2C buses and an MPU-6050 probe
(WHO_AM_I only: nothing is written), CAN interfaces and their state, the camera stack, the GPIO pin
factory, and real-time capability (SCHED_FIFO tried on a short-lived thread, rtprio and memlock limits,
PREEMPT_RT, isolated CPUs).

It only reads: ``/proc``, ``/sys``, ``/dev``, ``/etc/udev/rules.d``, ``/etc/group``, the boot config,
package metadata, resource limits; it runs ``ip``, ``vcgencmd`` and ``rpicam-hello --list-cameras``
when they exist. A missing file is a finding, never a crash; a check that fails unexpectedly is
reported as a warning naming the exception. Exit status 0, unless ``--strict`` and something failed (1).

Example::

    edge doctor                 # the table
    edge doctor --json          # every item as JSON
    edge doctor --no-probe      # do not touch the I2C buses or cameras

    checks = Doctor().run()     # from Python: a list of Check
"""

from __future__ import annotations

import argparse
import json
import os
import socket
from typing import Any, Callable, Iterable

from edge.doctor.backends import InferenceChecks
from edge.doctor.base import FAIL, OK, SECTIONS, WARN, Check
from edge.doctor.devices import DeviceChecks
from edge.doctor.host import PlatformChecks
from edge.doctor.realtime import RealtimeChecks
from edge.doctor.report import format_report, summary

__all__ = ["FAIL", "OK", "SECTIONS", "WARN", "Check", "Doctor", "add_arguments", "format_report", "run", "summary"]


class Doctor(PlatformChecks, InferenceChecks, DeviceChecks, RealtimeChecks):
    """Runs the checks. ``root`` prefixes every file path (a mounted SD-card image, or a test tree; the
    Python, package, limit and scheduler checks still describe the running interpreter, and commands
    such as ``ip`` run only when ``root`` is ``/``). ``probe``: read WHO_AM_I on the I2C buses and list
    cameras. ``i2c_buses``: bus numbers to probe (default: every ``/dev/i2c-*``). ``open_i2c``:
    ``bus_number -> SMBus-like`` (default ``smbus2.SMBus``)."""

    def __init__(self, root: str | os.PathLike = "/", *, probe: bool = True, i2c_buses: Iterable[int] | None = None,
                 open_i2c: Callable[[int], Any] | None = None, command_timeout_s: float = 5.0):
        super().__init__(root, probe=probe, i2c_buses=i2c_buses, open_i2c=open_i2c, command_timeout_s=command_timeout_s)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print every check as JSON")
    p.add_argument("--strict", action="store_true", help="exit 1 when any check fails")
    p.add_argument("--no-probe", action="store_true", help="do not read the I2C buses or list cameras")
    p.add_argument("--i2c-bus", type=int, action="append", default=None, metavar="N",
                   help="probe only this bus (repeatable)")
    p.add_argument("--section", action="append", choices=SECTIONS, default=None,
                   help="run only this section (repeatable)")
    p.add_argument("--root", default="/", help="read files under this directory instead of / (a mounted SD card); "
                   "Python, packages and limits are still this machine's")


def run(args: argparse.Namespace) -> int:
    doctor = Doctor(args.root, probe=not args.no_probe, i2c_buses=args.i2c_bus)
    checks = doctor.run(args.section or SECTIONS)
    if args.json:
        print(json.dumps({"host": socket.gethostname(), "root": doctor.root, "summary": summary(checks),
                          "checks": [c.to_dict() for c in checks]}, indent=2))
    else:
        print(format_report(checks))
    return 1 if args.strict and summary(checks)[FAIL] else 0
