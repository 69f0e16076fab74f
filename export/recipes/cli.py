"""The command line the single-bundle recipes share (``python -m export.recipes.<name>``).

:func:`single_bundle_main` parses ``--out``, ``--tiny``, ``--epochs``, ``--threads``, ``--keep DIR``
(the trained weights as safetensors), ``--table BUNDLE``, ``--requantize BUNDLE...``, ``--json`` and
``--quiet``, builds the recipe's bundle and records the command line it was run with in the
manifest's provenance. :func:`add_requantize_flag` and :func:`requantize_each` are the
``--requantize`` flag of every recipe with its own command line.
:func:`progress_printer` is the recipes' progress sink (stderr, flushed; nothing with ``quiet``).
The recipes with their own command line (traction, hybrid) build it from the same pieces:
:func:`add_build_flags` (``--tiny``, ``--epochs``, ``--table``), :func:`add_from_log_flags`
(``--from-log``, ``--no-sim``), :func:`configure` (the options applied to the config, and the command
line the provenance records) and :func:`print_bundle_table`.

Example (a recipe module's ``main``)::

    def main(argv=None):
        return single_bundle_main(argv, module=__name__, doc=__doc__, default_out="models/x.edgebundle",
                                  tiny_help="a tiny grid", config_class=RecipeConfig, build=build,
                                  results_table=results_table, requantize=requantize)
"""

from __future__ import annotations

import argparse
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


def selection_parser(module: str, doc: str, bundle_help: str, cache_help: str) -> argparse.ArgumentParser:
    """The command line of a selection command (choosing an app-side constant on validation runs): the
    bundle, ``--cache DIR`` for the simulated runs and ``--json OUT`` for every figure."""
    parser = argparse.ArgumentParser(prog=f"python -m {module}", description=doc.split("\n\n")[0])
    parser.add_argument("bundle", help=bundle_help)
    parser.add_argument("--cache", metavar="DIR", help=cache_help)
    parser.add_argument("--json", metavar="OUT", help="write every figure as JSON here too")
    return parser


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


def add_build_flags(parser: argparse.ArgumentParser, *, tiny_help: str, table_metavar: str = "BUNDLE",
                    table_help: str = "print the results table of an existing bundle and exit") -> None:
    """The options every recipe's build takes: ``--tiny`` (``tiny_help``: what the tiny config is),
    ``--epochs`` and ``--table``."""
    parser.add_argument("--tiny", action="store_true", help=tiny_help)
    parser.add_argument("--epochs", type=int, help="override the number of epochs")
    parser.add_argument("--table", metavar=table_metavar, help=table_help)


def configure(cfg: Any, args: argparse.Namespace, module: str, *words: str) -> str:
    """Apply the command line's ``--epochs``, ``--threads`` and ``--from-log``/``--no-sim`` (those the
    parser has) to ``cfg``; returns the command line to record in the provenance:
    ``python -m MODULE WORDS...`` (the recipe's own, e.g. ``--out PATH``) and those options."""
    parts = ["python", "-m", module, *words]
    if hasattr(args, "from_log"):
        parts += apply_from_log(cfg, args)
    parts += ["--tiny"] if args.tiny else []
    if args.epochs is not None:
        cfg.epochs = args.epochs
        parts += ["--epochs", str(args.epochs)]
    if getattr(args, "threads", None) is not None:
        cfg.threads = args.threads
        parts += ["--threads", str(args.threads)]
    return shlex.join(parts)


def print_bundle_table(bundle: str, results_table: Callable[[Any], str]) -> int:
    """``--table BUNDLE``: print ``results_table`` of the bundle's manifest. Returns the exit code 0."""
    from edge.bundle import read_bundle

    print(results_table(read_bundle(bundle).manifest.raw))
    return 0


def single_bundle_main(argv: Sequence[str] | None, *, module: str, doc: str, default_out: str, tiny_help: str,
                       config_class: Any, build: Callable[..., Any], results_table: Callable[[Any], str],
                       requantize: Callable[..., Any] | None = None) -> int:
    """Run a recipe that builds one bundle: ``config_class()`` (``.tiny()`` with ``--tiny``) given to
    ``build(cfg, out, progress=, command=, keep=)``; prints ``results_table(manifest)`` or the export
    summary as JSON. With ``requantize`` (``requantize(bundle, progress=)``), ``--requantize BUNDLE...``
    runs it on those bundles instead. A config with recordings (:class:`~export.recipes.shared.FromLogConfig`)
    takes ``--from-log``/``--no-sim``. Returns the exit code 0."""
    from export.recipes.shared import FromLogConfig

    parser = argparse.ArgumentParser(prog=f"python -m {module}", description=doc.split("\n\n")[0])
    parser.add_argument("--out", default=default_out, help="bundle to write")
    add_build_flags(parser, tiny_help=tiny_help)
    parser.add_argument("--threads", type=int, help="torch threads (default 1)")
    parser.add_argument("--keep", metavar="DIR", help="keep the trained weights (safetensors) here")
    if requantize is not None:
        add_requantize_flag(parser)
    parser.add_argument("--json", action="store_true", help="print the export summary as JSON on stdout")
    parser.add_argument("--quiet", action="store_true")
    if issubclass(config_class, FromLogConfig):
        add_from_log_flags(parser)
    args = parser.parse_args(argv)
    if getattr(args, "requantize", None):
        return requantize_each(args.requantize, requantize, args.quiet)
    if args.table:
        return print_bundle_table(args.table, results_table)
    cfg = config_class.tiny() if args.tiny else config_class()
    command = configure(cfg, args, module, "--out", str(args.out))
    result = build(cfg, args.out, progress=progress_printer(args.quiet), command=command, keep=args.keep)
    if args.json:
        print(json.dumps(result.summary(), indent=2))
    else:
        print(results_table(result.manifest))
    return 0
