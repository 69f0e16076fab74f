"""``edge can check MAPPING [--dbc F] [--bundle B]``: does a CAN mapping fit its DBC and the model?

Runs the check every CAN app runs at start-up (:func:`edge.drivers.can_check.check_mapping`): every
entry's signal exists, its unit converts to the bundle's, its sign bit and multiplexer are wired,
its message's cycle time suits the model's rate and the stale threshold that follows. Prints the
conversion table (DBC unit → model unit, gain, bias, sign bit, update period, stale threshold,
multiplexer), the errors and warnings, and what a non-strict load ignored. Exit status 1 when there
is an error (the app would refuse to start).

Example::

    edge can check hil_sim/data/van_vw_pq.mapping.json --bundle models/roll_sideslip.edgebundle
"""

from __future__ import annotations

import argparse
import json

#: The stale threshold the apps use by default, in model periods (``open_can_estimator``'s ``stale_periods``).
STALE_PERIODS = 2.5


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="can_command", metavar="ACTION", required=True)
    check = sub.add_parser("check", help="check a mapping against its DBC and a bundle; print the conversion table")
    check.add_argument("mapping", metavar="MAPPING", help="the CAN mapping JSON")
    check.add_argument("--dbc", action="append", metavar="F",
                       help="DBC file (repeatable; default: the one(s) the mapping names)")
    check.add_argument("--bundle", metavar="B", help="the model's bundle: its units and rate (default: no unit "
                                                     "conversion or rate checked)")
    check.add_argument("--no-strict", action="store_true", help="load the DBC without cantools' strict checks "
                                                                "(also \"strict\": false in the mapping)")
    check.add_argument("--json", action="store_true", help="print the table and findings as JSON")


def run(args: argparse.Namespace) -> int:
    from edge.drivers.can_check import check_mapping
    from edge.drivers.can_mapping import load_database, load_mapping
    from edge.drivers.can_units import manifest_units
    from edge.errors import EdgeValueError

    mapping = load_mapping(args.mapping)
    dbc = args.dbc or mapping.dbc
    if not dbc:
        raise EdgeValueError("the mapping names no 'dbc' file; pass --dbc F")
    db = load_database(dbc, strict=mapping.strict and not args.no_strict)
    units, rate_hz = None, None
    if args.bundle:
        from edge.bundle import read_bundle

        manifest = read_bundle(args.bundle).manifest
        units, rate_hz = manifest_units(manifest), manifest.rate_hz
    stale_after_s = mapping.stale_after_s or (STALE_PERIODS / rate_hz if rate_hz else None)
    check = check_mapping(mapping, db, units=units, rate_hz=rate_hz, stale_after_s=stale_after_s)
    if args.json:
        rows = [{"section": r.section, "name": r.name, "signal": r.signal, "frame": r.frame,
                 "from_unit": r.entry.from_unit if r.entry else r.dbc_unit, "to_unit": r.entry.to_unit if r.entry else None,
                 "gain": r.entry.gain if r.entry else None, "bias": r.entry.bias if r.entry else None,
                 "sign": r.entry.sign if r.entry else None, "update_s": r.update_s, "stale_s": r.stale_s,
                 "mux": r.mux} for r in check.rows]
        print(json.dumps({"rows": rows, "errors": check.errors, "warnings": check.warnings,
                          "ignored": check.ignored}, indent=2))
    else:
        print("\n".join(check.lines()))
    return 1 if check.errors else 0
