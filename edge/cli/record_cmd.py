"""``edge record DIR``: record a CAN bus on its own (no app), in the recorder's chunks.

Writes what :mod:`edge.record.recorder` writes (BLF frames, rotation, a disk budget, every finished
chunk readable after a kill), with the mapping and DBC attached when given so ``edge replay DIR
--app APP`` needs nothing else. To record an app's estimates and loop figures too, use
``edge run APP --record DIR``.

Example::

    edge record rec/ --channel can0 --mapping van.mapping.json --duration 600 --budget-mb 2000
"""

from __future__ import annotations

import argparse
import json
import time

from edge.cli.arguments import positive_seconds


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("directory", help="a new directory for the recording")
    p.add_argument("--interface", default="socketcan", help="python-can interface (default socketcan)")
    p.add_argument("--channel", default="can0", help="CAN channel (default can0)")
    p.add_argument("--mapping", default=None, help="CAN mapping JSON to store with the recording (and its DBC)")
    p.add_argument("--dbc", default=None, help="DBC to store (default: the mapping's)")
    p.add_argument("--duration", type=positive_seconds, default=None, help="seconds to record (default: until Ctrl-C)")
    p.add_argument("--chunk-mb", type=float, default=64.0, help="rotate after this many MB per chunk (default 64)")
    p.add_argument("--chunk-s", type=positive_seconds, default=None, help="rotate after this many seconds")
    p.add_argument("--budget-mb", type=float, default=None, help="keep at most this many MB (oldest chunks deleted)")
    p.add_argument("--format", default="blf", choices=("blf", "asc", "log", "trc"), help="CAN log format (default blf)")


def run(args: argparse.Namespace) -> int:
    from edge.clock import MonotonicClock
    from edge.drivers.can_source import load_mapping, open_can_bus
    from edge.record import Recorder, recording_attachments

    dbc = args.dbc or (load_mapping(args.mapping).dbc if args.mapping else None)
    recorder = Recorder(args.directory, chunk_bytes=int(args.chunk_mb * 1e6), chunk_s=args.chunk_s,
                        budget_bytes=int(args.budget_mb * 1e6) if args.budget_mb else None, can_format=args.format,
                        metadata={"source": f"{args.interface}:{args.channel}"},
                        attachments=recording_attachments(args.mapping, dbc))
    clock = MonotonicClock()
    bus = open_can_bus(args.interface, args.channel)
    frames = 0
    started = time.monotonic()
    try:
        end = None if args.duration is None else clock.now() + args.duration
        while end is None or clock.now() < end:
            msg = bus.recv(0.1)
            if msg is not None:
                recorder.can_frame(msg, clock.now())
                frames += 1
    except KeyboardInterrupt:
        pass
    finally:
        bus.shutdown()
        recorder.close()
    print(json.dumps({"directory": args.directory, "frames": frames, "seconds": round(time.monotonic() - started, 3),
                      **recorder.stats()}))
    return 0
