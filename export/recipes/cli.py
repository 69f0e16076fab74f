"""The command line the single-bundle recipes share (``python -m export.recipes.<name>``).

:func:`single_bundle_main` parses ``--out``, ``--tiny``, ``--epochs``, ``--threads``, ``--keep DIR``
(the trained weights as safetensors), ``--table BUNDLE``, ``--requantize BUNDLE...``, ``--json`` and
``--quiet``, builds the recipe's bundle and records the command line it was run with in the
manifest's provenance. :func:`add_requantize_flag` and :func:`requantize_each` are the
``--requantize`` flag of every recipe with its own command line.
:func:`progress_printer` is the recipes' progress sink (stderr, flushed; nothing with ``quiet``).

Example (a recipe module's ``main``)::

    def main(argv=None):
        return single_bundle_main(argv, module=__name__, doc=__doc__, default_out="models/x.edgebundle",
                                  tiny_help="a tiny grid", config_class=RecipeConfig, build=build,
                                  results_table=results_table, requantize=requantize)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shlex
import sys
from typing import Any, Callable, Sequence


def progress_printer(quiet: bool) -> Callable[[str], None]:
    """Print progress lines to stderr (flushed), or drop them when ``quiet``."""
    return (lambda _m: None) if quiet else (lambda m: print(m, file=sys.stderr, flush=True))


def add_requantize_flag(parser: argparse.ArgumentParser) -> None:
    """``--requantize BUNDLE [BUNDLE...]``: the recipe's ``requantize`` on each bundle instead of a build."""
    parser.add_argument("--requantize", nargs="+", metavar="BUNDLE",
                        help="rebuild these bundles' INT8 ONNX artifact with the current quantisation scheme from "
                             "their own FP32 ONNX, over the export's calibration and parity sets regenerated from the "
                             "config the bundle records (no training; every other artifact kept); in place")


def add_from_log_flags(parser: argparse.ArgumentParser) -> None:
    """``--from-log LOG [LOG...]`` and ``--no-sim``: a recipe whose config has ``from_log`` and ``simulate``."""
    parser.add_argument("--from-log", nargs="+", metavar="LOG", default=(),
                        help="train on these recordings (edge record / --record) or CAN logs too, features and "
                             "targets through each one's mapping (export.from_log)")
    parser.add_argument("--no-sim", action="store_true", help="with --from-log: train on the logs only")


def apply_from_log(cfg: Any, args: argparse.Namespace) -> list[str]:
    """Set ``cfg.from_log`` / ``cfg.simulate`` from :func:`add_from_log_flags`' options; returns those
    options as command-line words for the provenance's command."""
    cfg.from_log, cfg.simulate = tuple(args.from_log), not args.no_sim
    return (["--from-log", *args.from_log] if args.from_log else []) + (["--no-sim"] if args.no_sim else [])


def requantize_each(bundles: Sequence[str], requantize: Callable[..., Any], quiet: bool) -> int:
    """``requantize(bundle, progress=)`` on each bundle in turn (the ``--requantize`` flag). A bundle
    that cannot be re-quantised (its data or gates refuse it; nothing is written) is reported on
    stderr and the others still run. Returns 0, or 1 when any was refused."""
    from edge.errors import EdgeError

    say = progress_printer(quiet)
    refused = 0
    for bundle in bundles:
        try:
            requantize(bundle, progress=say)
        except EdgeError as exc:
            refused += 1
            print(f"[requantize] {bundle}: not re-quantised, left as it was: {exc}", file=sys.stderr, flush=True)
    return 1 if refused else 0


def single_bundle_main(argv: Sequence[str] | None, *, module: str, doc: str, default_out: str, tiny_help: str,
                       config_class: Any, build: Callable[..., Any], results_table: Callable[[Any], str],
                       requantize: Callable[..., Any] | None = None) -> int:
    """Run a recipe that builds one bundle: ``config_class()`` (``.tiny()`` with ``--tiny``) given to
    ``build(cfg, out, progress=, command=, keep=)``; prints ``results_table(manifest)`` or the export
    summary as JSON. With ``requantize`` (``requantize(bundle, progress=)``), ``--requantize BUNDLE...``
    runs it on those bundles instead. Returns the exit code 0."""
    parser = argparse.ArgumentParser(prog=f"python -m {module}", description=doc.split("\n\n")[0])
    parser.add_argument("--out", default=default_out, help="bundle to write")
    parser.add_argument("--tiny", action="store_true", help=tiny_help)
    parser.add_argument("--epochs", type=int, help="override the number of epochs")
    parser.add_argument("--threads", type=int, help="torch threads (default 1)")
    parser.add_argument("--keep", metavar="DIR", help="keep the trained weights (safetensors) here")
    parser.add_argument("--table", metavar="BUNDLE", help="print the results table of an existing bundle and exit")
    if requantize is not None:
        add_requantize_flag(parser)
    parser.add_argument("--json", action="store_true", help="print the export summary as JSON on stdout")
    parser.add_argument("--quiet", action="store_true")
    from_logs = "from_log" in {f.name for f in dataclasses.fields(config_class)}
    if from_logs:
        add_from_log_flags(parser)
    args = parser.parse_args(argv)
    if getattr(args, "requantize", None):
        return requantize_each(args.requantize, requantize, args.quiet)
    if args.table:
        from edge.bundle import read_bundle

        print(results_table(read_bundle(args.table).manifest.raw))
        return 0
    cfg = config_class.tiny() if args.tiny else config_class()
    if args.epochs is not None:
        cfg.epochs = args.epochs
    if args.threads is not None:
        cfg.threads = args.threads
    parts = ["python", "-m", module, "--out", str(args.out)]
    parts += apply_from_log(cfg, args) if from_logs else []
    parts += ["--tiny"] if args.tiny else []
    parts += ["--epochs", str(args.epochs)] if args.epochs is not None else []
    parts += ["--threads", str(args.threads)] if args.threads is not None else []
    result = build(cfg, args.out, progress=progress_printer(args.quiet), command=shlex.join(parts), keep=args.keep)
    if args.json:
        print(json.dumps(result.summary(), indent=2))
    else:
        print(results_table(result.manifest))
    return 0
