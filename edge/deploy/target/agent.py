"""The agent: the command line the target package offers when it runs on a robot (``python3 -c`` over
ssh, see :mod:`edge.deploy.remote`) or locally (``python -m edge.deploy.target.agent``). Each command
prints one JSON object on stdout; an error is ``{"error": {"type": ..., "message": ...}}`` and exit 1.
"""

from __future__ import annotations

import json
import sys

from .config import TargetConfig
from .install import Target


def _error_payload(exc: BaseException) -> dict:
    kinds = [c.__name__ for c in type(exc).__mro__]
    kind = next((k for k in ("IntegrityError", "EdgeValueError", "OperationError") if k in kinds), "OperationError")
    return {"error": {"type": kind, "message": str(exc)}}


def agent_main(argv) -> int:
    """``status|list|install|rollback|init DIR [options]``; prints one JSON object on stdout."""
    import argparse

    p = argparse.ArgumentParser(prog="edge-target-agent")
    p.add_argument("command", choices=("status", "list", "install", "rollback", "init"))
    p.add_argument("directory")
    p.add_argument("--size", type=int)
    p.add_argument("--sha256")
    p.add_argument("--meta", default="{}", help="JSON: name, version, signed_by, source")
    p.add_argument("--upload", help="install DIR/.uploads/<name> instead of stdin")
    p.add_argument("--config", help="JSON config for init")
    p.add_argument("--prepare-upload", action="store_true", help="status: also create the uploads directory")
    args = p.parse_args(argv)
    target = Target(args.directory)
    try:
        if args.command == "status":
            if args.prepare_upload:
                target._ensure_dirs()
            out = target.status()
        elif args.command == "list":
            cur = target.current_id()
            out = {"directory": target.directory, "current": cur,
                   "versions": [v.to_dict() for v in target.versions()]}
        elif args.command == "install":
            meta = json.loads(args.meta)
            if args.upload:
                out = target.install_upload(args.upload, meta, args.sha256)
            else:
                out = target.install(sys.stdin.buffer, args.size, args.sha256, meta)
        elif args.command == "rollback":
            out = target.rollback()
        else:
            target.write_config(TargetConfig.from_dict(json.loads(args.config or "{}"), "--config"))
            out = target.status()
    except (OSError, ValueError) as exc:
        sys.stdout.write(json.dumps(_error_payload(exc)) + "\n")
        return 1
    sys.stdout.write(json.dumps(out) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(agent_main(sys.argv[1:]))
