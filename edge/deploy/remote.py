"""Remote targets over OpenSSH: ``edge flash BUNDLE --target pi@robot.local:edge-models``.

The flasher uses the system ``ssh`` (and ``rsync`` or ``scp`` for the copy when asked), so keys,
``~/.ssh/config``, agents and jump hosts work exactly as they do for the user, and nothing prompts
(``BatchMode=yes``: authorise a key first with ``ssh-copy-id``). On the robot it runs
the package ``edge/deploy/target/`` itself, sent as the program text of ``python3 -c``
(:func:`agent_program`): the robot needs only
Python 3.7+ and sshd, and a remote install is the very same code as a local one.

Transports (``transport=``):

- ``"ssh"`` (default): the bundle is streamed through the ssh connection into the installer's stdin;
  one connection, and the target stays locked for the whole copy.
- ``"rsync"``: ``rsync --partial`` copies the bundle into ``DIR/.uploads/<sha256>.edgebundle`` first
  (an interrupted copy resumes), then the installer hashes it again and switches.
- ``"scp"``: as rsync, with scp.

Target syntax: ``[user@]host[:dir]``, ``[user@][ipv6]:dir`` or ``ssh://[user@]host[:port][/dir]``
(as git reads it: ``/dir`` absolute, ``/~/dir`` in the home); ``dir`` defaults to ``edge-models`` in
the remote user's home. A string with a ``/`` before any ``:`` (or no ``@`` and no ``:``) is a local
directory, and it must exist (``edge flash --init`` makes a new one). What is valid (:func:`parse_target`):
``user`` a POSIX user name (portable filename characters, not starting with ``-``, at most 32), ``host`` an
RFC 1123 host name (labels of letters, digits and inner ``-``; so an ssh_config alias with ``_`` is
refused), a dotted IPv4 address or an IPv6 address in brackets; no target and no ``dir`` starts with
``-``, and ssh, scp and rsync get ``--`` before the host, so nothing in a target is read as an option.

Example::

    remote = SshTarget(parse_target("pi@robot.local:edge-models"), identity="~/.ssh/id_ed25519")
    print(remote.status()["current"])
    remote.install_bytes(data, sha256_hex, {"name": "roll", "version": "1.2.0"})
"""

from __future__ import annotations

import base64
import ipaddress
import json
import os
import re
import shlex
import shutil
import subprocess
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from edge.deploy import target as _target_module
from edge.deploy.target import TargetConfig, checkpoint
from edge.errors import EdgeValueError, IntegrityError, OperationError, UnavailableError

DEFAULT_REMOTE_DIR = "edge-models"
TRANSPORTS = ("ssh", "rsync", "scp")


@dataclass(frozen=True)
class SshSpec:
    """Where a remote target is: ``user@host``, optional port, directory on the robot."""

    host: str
    user: str | None = None
    port: int | None = None
    directory: str = DEFAULT_REMOTE_DIR

    @property
    def destination(self) -> str:
        return f"{self.user}@{self.host}" if self.user else self.host

    @property
    def copy_host(self) -> str:
        """The host as scp/rsync want it before ``:path`` (IPv6 addresses in brackets)."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{self.user}@{host}" if self.user else host

    def __str__(self) -> str:
        port = f" port {self.port}" if self.port else ""
        return f"{self.destination}:{self.directory}{port}"


# A user name as POSIX defines it (the portable filename characters, not starting with '-'), at most 32 long
# (useradd's limit); a host name label as RFC 1123 defines it (letters, digits, '-' inside, 1-63 long).
_USER_RE = re.compile(r"[A-Za-z0-9._][A-Za-z0-9._-]{0,31}")
_LABEL_RE = re.compile(r"[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?")
TARGET_FORMS = ("an existing directory on this machine (make a new one with `edge flash --init --target DIR`), or a "
                "robot as [user@]host[:dir] or ssh://[user@]host[:port][/dir]: user a POSIX user name, host an RFC 1123 "
                "host name, an IPv4 address or an IPv6 address in brackets, dir not starting with '-'")


def _refused(text: str, why: str) -> EdgeValueError:
    return EdgeValueError(f"--target {text!r}: {why}; expected {TARGET_FORMS}")


def parse_target(text: str | os.PathLike, *, create: bool = False) -> "SshSpec | Path":
    """A local directory (a :class:`Path`) or a remote :class:`SshSpec`, by scp's rules (module docstring).

    A string is local only when it names an existing directory, or, with ``create`` (``edge flash --init``),
    a directory to make; an ``os.PathLike`` is always local. Anything else must be a valid remote
    (:data:`TARGET_FORMS`): nothing that starts with ``-`` ever reaches ssh, and a typo is refused rather
    than made into a directory tree here."""
    if isinstance(text, os.PathLike):
        return Path(text)
    text = str(text)
    if not text:
        raise _refused(text, "got an empty string")
    if text.startswith("-"):
        raise _refused(text, "a target must not start with '-' (ssh would read it as an option)")
    if text.startswith("ssh://"):
        return _parse_ssh_url(text)
    colon, slash = text.find(":"), text.find("/")
    if colon > 0 and (slash == -1 or colon < slash) or text.startswith("[") or ("@" in text and slash == -1):
        try:
            return _parse_scp_like(text)
        except EdgeValueError:
            if os.path.isdir(text):  # scp would call it a host; a directory of that name is what was meant
                return Path(text)
            raise
    if os.path.isdir(text) or create:
        return Path(text)
    raise _refused(text, "no such directory here, and not user@host[:dir] either")


def _parse_ssh_url(text: str) -> SshSpec:
    hostpart, slash, path = text[len("ssh://"):].partition("/")
    user, at, hostport = hostpart.rpartition("@")
    port = None
    bracketed = hostport.startswith("[")
    if bracketed:
        host, _, tail = hostport[1:].partition("]")
        if tail.startswith(":"):
            port = tail[1:]
    else:
        host, _, port = hostport.partition(":")
    if not port:
        port_n = None
    elif port.isdigit() and 0 < int(port) < 65536:
        port_n = int(port)
    else:
        raise _refused(text, f"the port must be a number in 1..65535, got {port!r}")
    # As git reads ssh:// URLs: /abs/dir is absolute, /~/dir is in the remote user's home.
    directory = (path if path.startswith("~") else "/" + path) if slash and path else DEFAULT_REMOTE_DIR
    return _checked(text, user if at else None, host, bracketed, directory, port_n)


def _parse_scp_like(text: str) -> SshSpec:
    at = text.rfind("@", 0, text.find("[") if "[" in text else len(text))
    start = at + 1
    bracketed = text[start:start + 1] == "["
    if bracketed:
        end = text.find("]", start)
        if end < 0:
            raise _refused(text, "unclosed '[' around an IPv6 address")
        host, rest = text[start + 1:end], text[end + 1:]
        if rest and not rest.startswith(":"):
            raise _refused(text, f"expected ':' or nothing after the ']', got {rest!r}")
        directory = rest[1:]
    else:
        host, _, directory = text[start:].partition(":")
    return _checked(text, text[:at] if at >= 0 else None, host, bracketed, directory or DEFAULT_REMOTE_DIR)


def _checked(text: str, user: str | None, host: str, bracketed: bool, directory: str,
             port: int | None = None) -> SshSpec:
    """The spec, once user, host and directory are what ``TARGET_FORMS`` allows."""
    if user is not None and not _USER_RE.fullmatch(user):
        raise _refused(text, f"{user!r} is not a POSIX user name")
    if not _valid_host(host, bracketed):
        raise _refused(text, f"{host!r} is not a host name or an IP address")
    if directory.startswith("-"):
        raise _refused(text, f"the remote directory {directory!r} must not start with '-' (write ./{directory})")
    return SshSpec(host, user, port, directory)


def _valid_host(host: str, bracketed: bool) -> bool:
    """RFC 1123 host name (a trailing dot allowed), dotted IPv4, or (in brackets) IPv6 with an optional zone."""
    # RFC 1123 2.1: an all-numeric name must be a dotted IPv4 address.
    if bracketed or re.fullmatch(r"[0-9.]+", host):
        try:
            (ipaddress.IPv6Address if bracketed else ipaddress.IPv4Address)(host)
        except ValueError:
            return False
        return True
    name = host[:-1] if host.endswith(".") else host
    return 0 < len(name) <= 253 and all(_LABEL_RE.fullmatch(label) for label in name.split("."))


AGENT_PACKAGE = "edge_target_agent"  # the target package's name on the robot, apart from any installed edge

# Runs on the robot: serve the target package's module sources (SOURCES, by module name) from memory as
# the package AGENT_PACKAGE, so its relative imports resolve among themselves, then run its agent.
_AGENT_BOOT = r"""
import importlib.abc, importlib.util, sys


class _Sources(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    def _key(self, name):
        if name == AGENT_PACKAGE:
            return "__init__"
        if name.startswith(AGENT_PACKAGE + "."):
            return name[len(AGENT_PACKAGE) + 1:]
        return None

    def find_spec(self, name, path=None, target=None):
        key = self._key(name)
        if key not in SOURCES:
            return None
        return importlib.util.spec_from_loader(name, self, is_package=key == "__init__")

    def create_module(self, spec):
        return None

    def exec_module(self, module):
        key = self._key(module.__name__)
        exec(compile(SOURCES[key], "%s/%s.py" % (AGENT_PACKAGE, key), "exec"), module.__dict__)


sys.meta_path.insert(0, _Sources())
raise SystemExit(importlib.import_module(AGENT_PACKAGE + ".agent").agent_main(sys.argv[1:]))
"""


def agent_program() -> str:
    """``python3 -c`` text that runs the package edge/deploy/target/ on the robot: its module sources and a
    small in-memory importer (compressed, base64: no quoting issues)."""
    package = Path(_target_module.__file__).parent
    sources = {p.stem: p.read_text() for p in sorted(package.glob("*.py"))}
    program = "AGENT_PACKAGE = %r\nSOURCES = %r\n%s" % (AGENT_PACKAGE, sources, _AGENT_BOOT)
    blob = base64.b64encode(zlib.compress(program.encode(), 9)).decode()
    return ("import base64,zlib;exec(compile(zlib.decompress(base64.b64decode('%s')),"
            "'edge-target-agent','exec'))" % blob)


class SshTarget:
    """A target directory on another machine, reached with the system ssh.

    ``identity``: a private key file (``ssh -i``, with ``IdentitiesOnly``). ``port`` overrides the
    spec's. ``ssh_options``: extra ``-o`` options (``UserKnownHostsFile=...``). ``remote_python``:
    the interpreter on the robot. ``connect_timeout_s``: how long to wait for the robot to answer.
    Methods return the JSON dicts of :mod:`edge.deploy.target`'s agent and raise edge's errors.
    """

    def __init__(self, spec: SshSpec, *, identity: str | os.PathLike | None = None, port: int | None = None,
                 ssh_options: Sequence[str] = (), remote_python: str = "python3", transport: str = "ssh",
                 connect_timeout_s: float = 10.0, ssh: str = "ssh"):
        if transport not in TRANSPORTS:
            raise EdgeValueError(f"transport: expected one of {TRANSPORTS}, got {transport!r}")
        self.spec = spec
        self.identity = os.path.expanduser(os.fspath(identity)) if identity else None
        self.port = port or spec.port
        self.ssh_options = tuple(ssh_options)
        self.remote_python = remote_python
        self.transport = transport
        self.connect_timeout_s = connect_timeout_s
        self.ssh = ssh
        self.label = str(SshSpec(spec.host, spec.user, self.port, spec.directory))
        self._remote_dir: str | None = None
        if shutil.which(ssh) is None:
            raise UnavailableError(f"no {ssh!r} command on this machine; install OpenSSH's client (apt install "
                                   "openssh-client)")

    # -- command lines ----------------------------------------------------------------------------

    def _options(self, port_flag: str) -> list[str]:
        opts = ["-o", "BatchMode=yes", "-o", f"ConnectTimeout={max(1, int(round(self.connect_timeout_s)))}",
                "-o", "ServerAliveInterval=5", "-o", "ServerAliveCountMax=6"]
        if self.port:
            opts += [port_flag, str(self.port)]
        if self.identity:
            opts += ["-i", self.identity, "-o", "IdentitiesOnly=yes"]
        for o in self.ssh_options:
            opts += ["-o", o]
        return opts

    def ssh_argv(self, remote_command: str) -> list[str]:
        return [self.ssh, *self._options("-p"), "--", self.spec.destination, remote_command]

    def _agent_args(self, command: str, *options: str) -> list[str]:
        """The agent's command line: the directory after ``--``, so that it is never read as an option."""
        return [command, *options, "--", self.spec.directory]

    def _agent_argv(self, *args: str) -> list[str]:
        command = " ".join([shlex.quote(self.remote_python), "-c", shlex.quote(agent_program()),
                            *(shlex.quote(a) for a in args)])
        return self.ssh_argv(command)

    # -- running the agent ------------------------------------------------------------------------

    def _run_agent(self, args: Sequence[str], payload: bytes | None = None, what: str = "") -> dict[str, Any]:
        argv = self._agent_argv(*args)
        try:
            proc = subprocess.Popen(argv, stdin=subprocess.PIPE if payload is not None else subprocess.DEVNULL,
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        except OSError as exc:
            raise UnavailableError(f"could not start {self.ssh!r}: {exc}") from exc
        rest = payload
        if payload is not None:
            half = len(payload) // 2
            try:
                proc.stdin.write(payload[:half])  # type: ignore[union-attr]
                proc.stdin.flush()  # type: ignore[union-attr]
                checkpoint("transfer")
                rest = payload[half:]
            except BrokenPipeError:
                rest = None  # the robot stopped reading (it reports why on stdout)
        try:
            out, err = proc.communicate(rest)
        except BrokenPipeError:
            out, err = proc.communicate()
        return self._parse(proc.returncode, out, err, what or args[0])

    def _parse(self, code: int, out: bytes, err: bytes, what: str) -> dict[str, Any]:
        text = out.decode(errors="replace").strip()
        errs = err.decode(errors="replace").strip()
        last = text.splitlines()[-1] if text else ""
        result = None
        if last.startswith("{"):
            try:
                result = json.loads(last)
            except ValueError:
                result = None
        if isinstance(result, dict) and "error" in result:
            kind = result["error"].get("type")
            message = f"{self.label}: {result['error'].get('message')}"
            error_class = {"IntegrityError": IntegrityError, "EdgeValueError": EdgeValueError}.get(kind, OperationError)
            raise error_class(message)
        if code == 0 and isinstance(result, dict):
            return result
        tail = errs.splitlines()[-3:] if errs else []
        if code == 255:
            raise OperationError(
                f"could not reach {self.label} over ssh ({'; '.join(tail) or 'no message'}). Check the host name and "
                "port, that sshd runs on the robot, and that your key is authorised there (ssh-copy-id); edge runs "
                "ssh with BatchMode=yes, so it never asks for a password."
            )
        if code == 127 or any("not found" in line and self.remote_python in line for line in tail):
            raise UnavailableError(
                f"{self.label}: {self.remote_python!r} was not found on the robot; install Python 3 there "
                "(sudo apt install python3) or pass --remote-python"
            )
        raise OperationError(
            f"{self.label}: {what} failed on the robot (exit {code}): {'; '.join(tail) or text[-300:]}")

    # -- the target API ---------------------------------------------------------------------------

    def status(self, prepare_upload: bool = False) -> dict[str, Any]:
        args = self._agent_args("status", *(["--prepare-upload"] if prepare_upload else []))
        status = self._run_agent(args, what="reading the target's status")
        self._remote_dir = status["directory"]
        return status

    def config(self) -> TargetConfig:
        return TargetConfig.from_dict(self.status()["config"], f"{self.label}/edge-target.json")

    def listing(self) -> dict[str, Any]:
        return self._run_agent(self._agent_args("list"), what="listing versions")

    def write_config(self, config: TargetConfig) -> dict[str, Any]:
        return self._run_agent(self._agent_args("init", "--config", json.dumps(config.to_dict())),
                               what="writing edge-target.json")

    def rollback(self) -> dict[str, Any]:
        return self._run_agent(self._agent_args("rollback"), what="rollback")

    def install_bytes(self, data: bytes, sha256: str, meta: dict[str, Any],
                      source_path: str | os.PathLike | None = None) -> dict[str, Any]:
        """Install ``data`` (the verified bundle's bytes, hashing to ``sha256``) on the robot."""
        meta_json = json.dumps(meta)
        if self.transport == "ssh":
            return self._run_agent(self._agent_args("install", "--size", str(len(data)), "--sha256", sha256,
                                                    "--meta", meta_json), payload=data, what="install")
        upload = f"{sha256}.edgebundle"
        self.status(prepare_upload=True)  # creates DIR/.uploads and learns DIR's absolute path
        remote_path = f"{self._remote_dir}/.uploads/{upload}"
        self._copy(data, source_path, remote_path)
        return self._run_agent(self._agent_args("install", "--upload", upload, "--sha256", sha256, "--meta", meta_json),
                               what="install")

    def _copy(self, data: bytes, source_path: str | os.PathLike | None, remote_path: str) -> None:
        import tempfile

        tool = self.transport
        if shutil.which(tool) is None:
            raise UnavailableError(f"transport {tool!r}: no {tool} command on this machine (apt install {tool}), "
                                   "or use --transport ssh")
        with tempfile.TemporaryDirectory(prefix="edge-flash-") as tmp:
            # Copy exactly the verified bytes, not the file again (it could have changed since).
            local = Path(tmp) / "bundle.edgebundle"
            local.write_bytes(data)
            dest = f"{self.spec.copy_host}:{remote_path}"
            if tool == "rsync":
                ssh_cmd = " ".join(shlex.quote(a) for a in [self.ssh, *self._options("-p")])
                argv = ["rsync", "--partial", "--protect-args", "-e", ssh_cmd, "--", str(local), dest]
            else:
                argv = ["scp", "-q", *self._options("-P"), "--", str(local), dest]
            proc = subprocess.run(argv, stdin=subprocess.DEVNULL, capture_output=True)
        if proc.returncode != 0:
            tail = proc.stderr.decode(errors="replace").strip().splitlines()[-3:]
            hint = ""
            if tool == "rsync" and any("not found" in t or "No such file" in t for t in tail):
                hint = " Is rsync installed on the robot (sudo apt install rsync)? Or use --transport ssh."
            raise OperationError(f"{self.label}: copying the bundle with {tool} failed (exit {proc.returncode}): "
                                 f"{'; '.join(tail)}.{hint} The installed version is unchanged.")
        checkpoint("transfer")
