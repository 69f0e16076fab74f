"""The ``edge`` command. Subcommands import their modules only when chosen, so ``edge --help`` is instant
and a device without the export toolchain can still run ``edge bench``."""

from __future__ import annotations

import argparse
import importlib
import sys

# name -> (module, one-line help). Each module has ``add_arguments(parser)`` and ``run(args) -> int``.
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "info": ("edge.runtime.info_cmd", "print a bundle's manifest as a table (or --json)"),
    "bench": ("edge.runtime.bench", "measure a bundle's latency against a rate budget"),
    "export": ("export.cli", "export a trained torch module to a checked bundle (ONNX, INT8 ONNX, INT8 TFLite)"),
    "flash": ("edge.deploy.flash", "install a bundle on a device (DIR or user@host) atomically; --rollback, --list, --init"),
    "probe": ("edge.cli.probe_cmd", "replay bundles' probes on this CPU: does each artifact give its export answers?"),
    "doctor": ("edge.doctor", "check this device: platform, backends, Coral, I2C/IMU, CAN, camera, GPIO, real-time"),
    "keygen": ("edge.cli.keygen_cmd", "make an Ed25519 key pair for signing bundles (OUT: private, OUT.pub: public)"),
    "can": ("edge.cli.can_check_cmd", "can check MAPPING: does a CAN mapping fit its DBC and a bundle? (the table)"),
    "record": ("edge.cli.record_cmd", "record a CAN bus into chunks (BLF + MCAP) that edge replay reads"),
    "replay": ("edge.cli.replay_cmd",
               "replay a recording or a CAN log (.log .asc .blf .trc) through an app in lockstep, with its report"),
    "run": ("edge.cli.run_cmd",
            "run an app: balancer, van, ev-brake, hybrid, tyre-load, traction (--sim: on the HIL simulator)"),
    "campaign": ("edge.cli.campaign_cmd",
                 "run a HIL campaign (apps x scenarios x faults x seeds) on Ray to a Parquet table and an HTML report"),
}


def build_parser(argv: list[str]) -> argparse.ArgumentParser:
    from edge import __version__

    parser = argparse.ArgumentParser(prog="edge", description="Edge-inference runtime for Pi-class robots and vehicles.")
    parser.add_argument("--version", action="version", version=f"edge {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    chosen = _chosen_subcommand(argv)
    for name, (module, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == chosen:  # only the chosen subcommand's module is imported
            importlib.import_module(module).add_arguments(p)
    return parser


def _chosen_subcommand(argv: list[str]) -> str | None:
    for arg in argv:
        if not arg.startswith("-"):
            return arg if arg in SUBCOMMANDS else None
    return None


def main(argv: list[str] | None = None) -> int:
    from edge.errors import EdgeError

    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    module = importlib.import_module(SUBCOMMANDS[args.command][0])
    try:
        return int(module.run(args) or 0)
    except EdgeError as exc:
        print(f"edge {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"edge {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
