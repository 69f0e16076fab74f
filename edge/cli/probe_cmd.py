"""``edge probe BUNDLE...``: does this machine give each artifact's export answers?

Every bundle carries a probe (inputs and what each artifact answered at export). This replays it on
every model artifact this machine can run (the EdgeTPU's compiled model needs the device) and prints
one line per artifact with the largest difference, its tolerance and this CPU's integer-kernel class
(:mod:`edge.runtime.cpu`), next to the kernel class the export measured on. Run it on a robot after
``edge flash``, or under emulation for another instruction set (``.ci/aarch64.sh`` does, for the
Pi 4's and Pi 5's cores). Exit status 1 when any artifact misses its tolerance.

Example::

    edge probe models/*.edgebundle
    edge probe models/camera_angle_64.edgebundle --artifact model_int8.onnx --json
"""

from __future__ import annotations

import argparse
import json


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("bundles", nargs="+", metavar="BUNDLE", help="bundles to replay the probe of")
    p.add_argument("--artifact", action="append", metavar="FILE",
                   help="only this artifact (repeatable; default: every model artifact this CPU can run)")
    p.add_argument("--json", action="store_true", help="print the results as JSON")


def probe_bundles(paths: list[str], artifacts: list[str] | None = None) -> list[dict]:
    """One row per bundle and artifact: passed, max |difference| and tolerance per output, kernel classes."""
    from edge.bundle import read_bundle
    from edge.deploy.probe import probe_check
    from edge.runtime import load
    from edge.runtime.cpu import kernel_class

    rows = []
    for path in paths:
        bundle = read_bundle(path)
        measured_on = (bundle.manifest.raw.get("parity") or {}).get("measured_on") or {}
        for art in bundle.manifest.models:
            if art.raw.get("target") == "edgetpu" or (artifacts and art.file not in artifacts):
                continue
            model = load(bundle, artifact=art.file, num_threads=1)  # read and verified once above
            try:
                result = probe_check(model)
            finally:
                model.close()
            rows.append({"bundle": str(path), "artifact": art.file, "passed": result.passed,
                         "max_abs_error": result.max_abs_error, "tolerance": result.tolerance,
                         "samples": result.samples, "kernel_class": kernel_class(),
                         "export_kernel_class": measured_on.get("kernel_class", "not recorded")})
    return rows


def _line(row: dict) -> str:
    worst = max(row["max_abs_error"], key=lambda k: row["max_abs_error"][k] / max(row["tolerance"][k], 1e-30))
    return (f"{'ok  ' if row['passed'] else 'FAIL'} {row['bundle']} {row['artifact']}: {worst} max |diff| "
            f"{row['max_abs_error'][worst]:.3g} (tolerance {row['tolerance'][worst]:.3g}, {row['samples']} samples)")


def run(args: argparse.Namespace) -> int:
    rows = probe_bundles(args.bundles, args.artifact)
    if args.json:
        print(json.dumps(rows, indent=1))
    else:
        if rows:
            print(f"this CPU: {rows[0]['kernel_class']}")
        for row in rows:
            print(_line(row) + (f" [export measured on {row['export_kernel_class']}]" if not row["passed"] else ""))
    return 0 if all(r["passed"] for r in rows) else 1
