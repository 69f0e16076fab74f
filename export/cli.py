"""``edge export`` (also ``python -m export``): a trained torch module -> one checked bundle.

Example (a recorded command line)::

    edge export export.models.mlp:roll_sideslip_mlp --weights runs/roll.safetensors \\
        --spec models/roll_sideslip.spec.json --calibration data/roll_calib.npz \\
        --out models/roll_sideslip.edgebundle --json

Progress per stage goes to stderr; ``--json`` prints a summary (or the error) on stdout.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

from edge.errors import EdgeError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("model", help="the torch module: 'package.module:factory' (called with --factory-kwargs)")
    parser.add_argument("--weights", help="trained weights: .safetensors or a torch state_dict file")
    parser.add_argument("--factory-kwargs", default="{}", metavar="JSON", help="keyword arguments for the factory, as JSON")
    parser.add_argument("--spec", required=True, help="JSON spec: model, rate_hz, inputs, outputs (manifest form), training")
    parser.add_argument("--calibration", required=True, help="calibration samples (.npy / .npz / .parquet), physical units")
    parser.add_argument("--eval", dest="evaluation", help="evaluation samples; default: hold back the tail of --calibration")
    parser.add_argument("--out", required=True, help="bundle to write (.edgebundle)")
    parser.add_argument("--opset", type=int, default=17, help="ONNX opset (default 17)")
    parser.add_argument("--eval-fraction", type=float, default=0.2, help="tail fraction held back for parity (default 0.2)")
    parser.add_argument("--no-per-channel", action="store_true", help="per-tensor instead of per-channel weight quantisation")
    parser.add_argument("--int16-activations", action="store_true", help="16-bit activations, 8-bit weights (int16x8)")
    parser.add_argument("--min-calibration-samples", type=int, default=32)
    parser.add_argument("--min-eval-samples", type=int, default=16)
    parser.add_argument("--max-calibration-samples", type=int, default=500)
    parser.add_argument("--probe-samples", type=int, default=8, help="samples stored in probe.npz for the self-test")
    parser.add_argument("--gate", action="append", default=[], metavar="KEY=VALUE",
                        help="parity gate, e.g. int8_rmse_rel=0.03, int8_min_agreement=0.98, rmse_abs.state.roll_rad=0.001, "
                             "max_abs.state=0.01 (repeatable)")
    parser.add_argument("--no-edgetpu", action="store_true", help="do not run edgetpu_compiler even if it is on PATH")
    parser.add_argument("--sign", metavar="PEM", help="sign the bundle with this Ed25519 private key")
    parser.add_argument("--keep-logs", metavar="DIR", help="copy the stage logs here (failed exports keep them in <out>.export-logs)")
    parser.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    parser.add_argument("--quiet", action="store_true", help="no progress output")


def parse_gates(items: list[str]) -> dict:
    from export.errors import SpecError

    gates: dict = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise SpecError(f"--gate {item!r}: expected KEY=VALUE")
        try:
            number = float(value)
        except ValueError:
            raise SpecError(f"--gate {item!r}: {value!r} is not a number") from None
        head, _, rest = key.partition(".")
        if head in ("rmse_abs", "max_abs"):
            if not rest:
                raise SpecError(f"--gate {item!r}: name the output, e.g. {head}.state=0.01 or {head}.state.roll_rad=0.01")
            gates.setdefault(head, {})[rest] = number
        else:
            gates[key] = number
    return gates


def _recorded_command(args: argparse.Namespace) -> str:
    """The command line that reproduces this export, rebuilt from the parsed arguments (so it is the
    same whether the export was started as ``edge export``, ``python -m export`` or ``edge.cli.main``)."""
    parts = ["edge", "export", args.model]
    for flag, value, default in (
        ("--weights", args.weights, None), ("--factory-kwargs", args.factory_kwargs, "{}"), ("--spec", args.spec, None),
        ("--calibration", args.calibration, None), ("--eval", args.evaluation, None), ("--out", args.out, None),
        ("--opset", args.opset, 17), ("--eval-fraction", args.eval_fraction, 0.2),
        ("--min-calibration-samples", args.min_calibration_samples, 32), ("--min-eval-samples", args.min_eval_samples, 16),
        ("--max-calibration-samples", args.max_calibration_samples, 500), ("--probe-samples", args.probe_samples, 8),
        ("--sign", args.sign, None),
    ):
        if value is not None and value != default:
            parts += [flag, str(value)]
    for flag, on in (("--no-per-channel", args.no_per_channel), ("--int16-activations", args.int16_activations),
                     ("--no-edgetpu", args.no_edgetpu)):
        if on:
            parts.append(flag)
    for gate in args.gate:
        parts += ["--gate", gate]
    return shlex.join(parts)


def run(args: argparse.Namespace) -> int:
    from export.errors import ParityGateError, SpecError, StageError
    from export.pipeline import ExportOptions, export_bundle
    from export.spec import ExportSpec, Gates

    def progress(message: str) -> None:
        if not args.quiet:
            print(message, file=sys.stderr, flush=True)

    try:
        try:
            factory_kwargs = json.loads(args.factory_kwargs)
        except ValueError as exc:
            raise SpecError(f"--factory-kwargs is not valid JSON ({exc})") from exc
        options = ExportOptions(
            opset=args.opset, eval_fraction=args.eval_fraction, per_channel=not args.no_per_channel,
            activations="int16" if args.int16_activations else "int8",
            min_calibration_samples=args.min_calibration_samples, min_eval_samples=args.min_eval_samples,
            max_calibration_samples=args.max_calibration_samples, probe_samples=args.probe_samples,
            edgetpu="off" if args.no_edgetpu else "auto", gates=Gates.from_dict(parse_gates(args.gate)),
            signing_key=args.sign, keep_logs=Path(args.keep_logs) if args.keep_logs else None,
        )
        result = export_bundle(
            args.model, ExportSpec.from_file(args.spec), args.calibration, args.out, weights=args.weights,
            factory_kwargs=factory_kwargs, evaluation=args.evaluation, options=options, progress=progress,
            provenance={"command": _recorded_command(args)},
        )
    except EdgeError as exc:
        if not args.json:
            raise
        error = {"ok": False, "error": str(exc), "type": type(exc).__name__}
        if isinstance(exc, StageError):
            error.update(stage=exc.stage, log=str(exc.log_path) if exc.log_path else None)
        if isinstance(exc, ParityGateError):
            error["failures"] = exc.failures
        print(json.dumps(error, indent=2))
        print(f"edge export: error: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(result.summary(), indent=2))
    return 0
