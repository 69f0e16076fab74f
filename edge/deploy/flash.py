"""``edge flash``: put a verified bundle on a device, atomically, and go back when it is worse.

::

    edge flash --init --target /home/pi/edge-models                        # make a new directory target here
    edge flash models/roll.edgebundle --target /home/pi/edge-models        # an existing directory on this machine
    edge flash models/roll.edgebundle --target pi@robot.local              # ~/edge-models on the robot
    edge flash --rollback --target pi@robot.local                          # back one version
    edge flash --list --target pi@robot.local
    edge flash --init --target pi@robot.local --require-signature --trusted-key keys/lab.pub --keep 5

Before anything is copied the bundle is read and checked here: manifest schema, every artifact's
size and sha256, and — when the target's ``edge-target.json`` requires it — an Ed25519 signature by
one of the keys *the target* trusts (``--trusted-key`` on the command line adds a requirement of
this machine's own). The target then receives exactly those bytes (their sha256 is checked on
arrival) and installs them as :mod:`edge.deploy.target` describes: staged, fsynced, ``current``
switched by one rename, the last ``keep_versions`` kept. A running app sees the switch through
:class:`edge.deploy.reload.ModelReloader`.

Library use::

    report = flash("models/roll.edgebundle", "pi@robot.local", identity="~/.ssh/id_ed25519")
    print(report.installed["id"], report.previous and report.previous["id"])
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import os
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

from edge.bundle import Bundle, load_trusted_keys, read_bundle
from edge.deploy.remote import TRANSPORTS, SshSpec, SshTarget, parse_target
from edge.deploy.target import DEFAULT_KEEP_VERSIONS, Target, TargetConfig, checkpoint
from edge.errors import BundleError, EdgeValueError, SignatureError


class LocalEndpoint:
    """A target directory on this machine, with the same methods as :class:`SshTarget`."""

    def __init__(self, directory: str | os.PathLike):
        self.target = Target(directory)
        self.label = self.target.directory

    def status(self) -> dict[str, Any]:
        return self.target.status()

    def config(self) -> TargetConfig:
        return self.target.config()

    def listing(self) -> dict[str, Any]:
        return {"directory": self.target.directory, "current": self.target.current_id(),
                "versions": [v.to_dict() for v in self.target.versions()]}

    def write_config(self, config: TargetConfig) -> dict[str, Any]:
        self.target.write_config(config)
        return self.target.status()

    def rollback(self) -> dict[str, Any]:
        return self.target.rollback()

    def install_bytes(self, data: bytes, sha256: str, meta: dict[str, Any], source_path=None) -> dict[str, Any]:
        return self.target.install(io.BytesIO(data), len(data), sha256, meta)


def open_target(target: str | os.PathLike, *, create: bool = False, identity: str | os.PathLike | None = None,
                port: int | None = None, ssh_options: Sequence[str] = (), transport: str = "ssh",
                remote_python: str = "python3", connect_timeout_s: float = 10.0) -> "LocalEndpoint | SshTarget":
    """A local directory or ``[user@]host[:dir]`` (see :func:`edge.deploy.remote.parse_target`: a string names
    an existing directory unless ``create``; a :class:`~pathlib.Path` is made on the first install)."""
    spec = parse_target(target, create=create)
    if isinstance(spec, SshSpec):
        return SshTarget(spec, identity=identity, port=port, ssh_options=ssh_options, transport=transport,
                         remote_python=remote_python, connect_timeout_s=connect_timeout_s)
    return LocalEndpoint(spec)


@dataclass
class Verified:
    """A bundle checked for a target: its parsed form, exact bytes, their sha256, and who signed it."""

    bundle: Bundle
    data: bytes = field(repr=False)
    sha256: str
    signed_by: str | None
    signature_note: str


def verify_for_target(path: str | os.PathLike, config: TargetConfig, extra_trusted_keys: Sequence[Any] | None = None,
                      target_label: str = "the target") -> Verified:
    """Check ``path`` as ``config`` demands (module docstring) and return the bytes that passed."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise BundleError(f"{path}: no such bundle file") from None
    except OSError as exc:
        raise BundleError(f"{path}: cannot read the bundle ({exc})") from exc
    digest = hashlib.sha256(data).hexdigest()
    signed_by = None
    notes = []
    if config.require_signature:
        try:
            bundle = read_bundle(path, trusted_keys=list(config.trusted_keys))
        except SignatureError as exc:
            raise SignatureError(f"{target_label} requires bundles signed by one of its {len(config.trusted_keys)} "
                                 f"trusted key(s); refusing to copy anything: {exc}") from exc
        signed_by = bundle.signed_by
        notes.append(f"signature verified (key {signed_by}, trusted by the target)")
    else:
        bundle = read_bundle(path)
        notes.append("signature not required by the target")
    if extra_trusted_keys:
        local = read_bundle(path, trusted_keys=extra_trusted_keys)
        signed_by = signed_by or local.signed_by
        notes.append(f"signature verified against --trusted-key (key {local.signed_by})")
    if hashlib.sha256(path.read_bytes()).hexdigest() != digest:
        raise BundleError(f"{path}: the file changed while it was being verified; wait for the writer to finish "
                          "and flash again")
    return Verified(bundle, data, digest, signed_by, "; ".join(notes))


@dataclass
class FlashReport:
    """What a flash did. ``installed``/``previous`` are install.json records (dicts)."""

    target: str
    model: str
    version: str
    sha256: str
    size_bytes: int
    signature: str
    installed: dict[str, Any] | None
    previous: dict[str, Any] | None
    pruned: list[str]
    already_current: bool
    dry_run: bool
    seconds: float
    warnings: list[str] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return dict(self.__dict__)

    def __str__(self) -> str:
        head = (f"{printable(self.model)} {printable(self.version)} (sha256 {self.sha256[:12]}, {self.size_bytes / 1024:.1f} KiB; "
                f"{self.signature})")
        if self.dry_run:
            return f"verified {head}; dry run: nothing copied to {self.target}"
        if self.already_current:
            return (f"{head} is already the current version on {self.target} ({printable(self.installed['id'])}); "
                    "nothing changed")
        lines = [f"installed {head}", f"  on {self.target} as {printable(self.installed['id'])} in {self.seconds:.2f} s"]
        lines.append(f"  replaces {printable(self.previous['id'])} (edge flash --rollback goes back to it)"
                     if self.previous else "  first version on this target")
        if self.pruned:
            lines.append(f"  removed old versions: {', '.join(printable(v) for v in self.pruned)}")
        lines += [f"  warning: {printable(w)}" for w in self.warnings]
        return "\n".join(lines)


def flash(bundle: str | os.PathLike, target: str | os.PathLike | LocalEndpoint | SshTarget, *,
          trusted_keys: Sequence[Any] | None = None, dry_run: bool = False, **target_options: Any) -> FlashReport:
    """Verify ``bundle`` for ``target`` and install it there. ``target_options`` go to :func:`open_target`."""
    t0 = time.perf_counter()
    endpoint = target if isinstance(target, (LocalEndpoint, SshTarget)) else open_target(target, **target_options)
    status = endpoint.status()
    config = TargetConfig.from_dict(status["config"], f"{endpoint.label}/edge-target.json")
    verified = verify_for_target(bundle, config, trusted_keys, target_label=f"target {endpoint.label}")
    checkpoint("verified")
    m = verified.bundle.manifest
    common = dict(target=endpoint.label, model=m.name, version=m.version, sha256=verified.sha256,
                  size_bytes=len(verified.data), signature=verified.signature_note)
    current = status.get("current")
    if dry_run:
        return FlashReport(**common, installed=None, previous=current, pruned=[], already_current=False, dry_run=True,
                           seconds=time.perf_counter() - t0)
    if current is not None and current.get("sha256") == verified.sha256:
        return FlashReport(**common, installed=current, previous=None, pruned=[], already_current=True, dry_run=False,
                           seconds=time.perf_counter() - t0)
    meta = {"name": m.name, "version": m.version, "signed_by": verified.signed_by,
            "source": f"{socket.gethostname()}:{Path(bundle).resolve()}"}
    result = endpoint.install_bytes(verified.data, verified.sha256, meta, source_path=bundle)
    return FlashReport(**common, installed=result["installed"], previous=result.get("previous"),
                       pruned=list(result.get("pruned", [])), already_current=bool(result.get("already_current")),
                       dry_run=False, seconds=time.perf_counter() - t0, warnings=list(result.get("warnings", [])))


def rollback(target: str | os.PathLike | LocalEndpoint | SshTarget, **target_options: Any) -> dict[str, Any]:
    """Switch ``target`` back one version; returns ``{"installed": <now current>, "previous": <was current>}``."""
    endpoint = target if isinstance(target, (LocalEndpoint, SshTarget)) else open_target(target, **target_options)
    return endpoint.rollback()


# --------------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------------


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("bundle", nargs="?", help="the .edgebundle to install (not with --rollback/--list/--init)")
    p.add_argument("--target", required=True, metavar="DIR|[user@]host[:dir]",
                   help="an existing directory here (--init makes a new one), or a robot over ssh as user@host[:dir] "
                   "(dir defaults to ~/edge-models there)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--rollback", action="store_true", help="switch current back to the version it replaced")
    mode.add_argument("--list", action="store_true", help="list the versions kept on the target")
    mode.add_argument("--init", action="store_true",
                      help="write the target's edge-target.json (with --require-signature, --trusted-key, --keep)")
    p.add_argument("--trusted-key", action="append", default=None, metavar="KEY",
                   help="flash: also require a signature by this public key (hex or file); "
                   "--init: a key the target trusts")
    p.add_argument("--require-signature", action="store_true", help="--init: the target accepts only signed bundles")
    p.add_argument("--keep", type=int, default=None, metavar="N",
                   help=f"--init: versions kept for rollback (default {DEFAULT_KEEP_VERSIONS})")
    p.add_argument("--dry-run", action="store_true", help="verify for the target, copy nothing")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    ssh = p.add_argument_group("remote targets")
    ssh.add_argument("-p", "--port", type=int, default=None, help="ssh port")
    ssh.add_argument("-i", "--identity", default=None, help="ssh private key file")
    ssh.add_argument("-o", "--ssh-option", action="append", default=[], metavar="OPTION",
                     help="extra ssh -o option, e.g. UserKnownHostsFile=/path (repeatable)")
    ssh.add_argument("--transport", choices=TRANSPORTS, default="ssh",
                     help="ssh: stream through the connection (default); rsync/scp: copy first, then install")
    ssh.add_argument("--remote-python", default="python3", help="the Python 3 on the robot (default python3)")
    ssh.add_argument("--connect-timeout", type=float, default=10.0, help="seconds to wait for the robot (default 10)")


def _print(args: argparse.Namespace, payload: Any, text: str) -> None:
    print(json.dumps(payload, indent=2, default=str) if args.json else text)


def printable(value: Any) -> str:
    """``value`` as one line of terminal text: what is not printable (newlines, ANSI escapes, bidi controls)
    escaped as ``repr`` writes it (``\\n``, ``\\x1b``, ``\\u202e``), and ``\\`` doubled so that no name
    can pose as an escape. A model name comes from a bundle, an install.json from the target: neither may
    forge a line of the listing."""
    return "".join(ch if ch.isprintable() and ch != "\\" else "\\\\" if ch == "\\" else repr(ch)[1:-1]
                   for ch in str(value))


def _listing_text(listing: dict[str, Any], label: str) -> str:
    rows = listing.get("versions", [])
    if not rows:
        return f"{label}: nothing installed"
    lines = [f"{label}:"]
    for v in rows:
        mark = "*" if v["id"] == listing.get("current") else " "
        signed = f"signed {printable(v['signed_by'])}" if v.get("signed_by") else "unsigned"
        fields = (v["id"], v.get("name"), v.get("version"), v.get("installed_at"))
        lines.append(" {} {}  {} {}  {}  {}".format(mark, *map(printable, fields), signed))
    lines.append("(* = current)")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    options = dict(identity=args.identity, port=args.port, ssh_options=args.ssh_option, transport=args.transport,
                   remote_python=args.remote_python, connect_timeout_s=args.connect_timeout)
    modal = args.rollback or args.list or args.init
    if modal and args.bundle:
        raise EdgeValueError("a bundle is given together with --rollback/--list/--init; use one or the other")
    if not modal and not args.bundle:
        raise EdgeValueError("expected a bundle to flash (or --rollback, --list, --init)")
    if not args.init and (args.require_signature or args.keep is not None):
        raise EdgeValueError("--require-signature and --keep configure a target: use them with --init")
    endpoint = open_target(args.target, create=args.init, **options)
    if args.init:
        keys = [k.hex() for k in load_trusted_keys(args.trusted_key)] if args.trusted_key else []
        config = TargetConfig(args.require_signature, keys,
                              args.keep if args.keep is not None else DEFAULT_KEEP_VERSIONS)
        TargetConfig.from_dict(config.to_dict(), "the options")  # the same checks the target applies
        status = endpoint.write_config(config)
        _print(args, status, f"{endpoint.label}: wrote edge-target.json {json.dumps(config.to_dict())}")
        return 0
    if args.list:
        listing = endpoint.listing()
        _print(args, listing, _listing_text(listing, endpoint.label))
        return 0
    if args.rollback:
        result = endpoint.rollback()
        _print(args, result,
               f"{endpoint.label}: rolled back from {printable(result['previous']['id'])} to "
               f"{printable(result['installed']['id'])}")
        return 0
    report = flash(args.bundle, endpoint, trusted_keys=args.trusted_key, dry_run=args.dry_run)
    _print(args, report.to_json(), str(report))
    return 0
