"""What every check family of ``edge doctor`` shares: a finding (:class:`Check`), package versions, and
:class:`DoctorBase`, which reads files under ``root``, runs commands and runs the sections.

File access goes through :meth:`DoctorBase.read` / :meth:`~DoctorBase.glob` so that ``root`` can be a
mounted SD card or a test tree; a missing file is a finding (None), never a crash.
"""

from __future__ import annotations

import glob
import os
import re
import shutil
import subprocess
from dataclasses import asdict, dataclass
from typing import Any, Callable, Iterable

OK, WARN, FAIL = "ok", "warn", "fail"
SECTIONS = ("platform", "backends", "edgetpu", "i2c", "can", "camera", "gpio", "realtime")


@dataclass(frozen=True)
class Check:
    """One finding: ``status`` ok / warn / fail, what was found (``detail``) and what to do (``fix``)."""

    section: str
    name: str
    status: str
    detail: str
    fix: str = ""

    def to_dict(self) -> dict[str, str]:
        return asdict(self)


def _version(dist: str) -> str | None:
    from importlib import metadata

    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def _first_version(*dists: str) -> tuple[str | None, str | None]:
    for d in dists:
        v = _version(d)
        if v is not None:
            return d, v
    return None, None


def _release(version: str | None) -> tuple[int, ...]:
    """The release numbers at the front of a version, compared as numbers: ``"2.14.0rc1"`` -> ``(2, 14, 0)``,
    ``()`` when there are none. Enough for the doctor's "older than" checks, and it needs no ``packaging``,
    which a device install (numpy only) does not have."""
    m = re.match(r"\d+(\.\d+)*", version or "")
    return tuple(int(part) for part in m.group(0).split(".")) if m else ()


def _try_import(module: str) -> str | None:
    """None when ``module`` imports, else the error (one line)."""
    import importlib

    try:
        importlib.import_module(module)
    except Exception as exc:  # a broken install raises anything (ImportError, AttributeError, OSError...)
        return f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
    return None


class DoctorBase:
    """The file, command and group helpers the check families share, and :meth:`run`; the constructor's
    arguments are described at :class:`edge.doctor.Doctor`."""

    def __init__(self, root: str | os.PathLike = "/", *, probe: bool = True, i2c_buses: Iterable[int] | None = None,
                 open_i2c: Callable[[int], Any] | None = None, command_timeout_s: float = 5.0):
        self.root = os.path.abspath(os.fspath(root))
        self.live = self.root == "/"
        self.probe = probe
        self.i2c_buses = list(i2c_buses) if i2c_buses is not None else None
        self.open_i2c = open_i2c
        self.command_timeout_s = command_timeout_s
        self._coral_present = False

    # -- file and command helpers -----------------------------------------------------------------

    def path(self, p: str) -> str:
        return os.path.join(self.root, p.lstrip("/"))

    def read(self, p: str, binary: bool = False) -> Any:
        try:
            with open(self.path(p), "rb") as fh:
                data = fh.read()
        except OSError:
            return None
        return data if binary else data.decode(errors="replace").strip()

    def glob(self, pattern: str) -> list[str]:
        """Matches of ``pattern`` (absolute, as on the device) returned as device paths."""
        found = glob.glob(self.path(pattern))
        return sorted("/" + os.path.relpath(f, self.root) for f in found)

    def exists(self, p: str) -> bool:
        return os.path.lexists(self.path(p))

    def command(self, *argv: str) -> str | None:
        """Output of a command (live systems only), or None when it is missing or fails."""
        if not self.live or shutil.which(argv[0]) is None:
            return None
        try:
            out = subprocess.run(argv, capture_output=True, text=True, timeout=self.command_timeout_s)
        except (OSError, subprocess.TimeoutExpired):
            return None
        return out.stdout if out.returncode == 0 else None

    # -- running ----------------------------------------------------------------------------------

    def run(self, sections: Iterable[str] = SECTIONS) -> list[Check]:
        checks: list[Check] = []
        for section in sections:
            method = getattr(self, f"check_{section}")
            try:
                checks.extend(method())
            except Exception as exc:  # a check that breaks is itself a finding, never a crash
                checks.append(Check(section, "checks", WARN,
                                    f"could not complete these checks: {type(exc).__name__}: {exc}",
                                    "please report this with `edge doctor --json`"))
        return checks

    def _user(self) -> tuple[str, int, int]:
        import pwd

        try:
            entry = pwd.getpwuid(os.geteuid())
            return entry.pw_name, entry.pw_uid, entry.pw_gid
        except KeyError:
            return str(os.geteuid()), os.geteuid(), os.getegid()

    def _group_members(self, group: str) -> tuple[int | None, set[str]]:
        text = self.read("/etc/group") or ""
        for line in text.splitlines():
            parts = line.split(":")
            if len(parts) >= 4 and parts[0] == group:
                try:
                    gid = int(parts[2])
                except ValueError:
                    gid = None
                return gid, {m for m in parts[3].split(",") if m}
        return None, set()

    def _group_check(self, section: str, name: str, group: str, why: str, needed: bool) -> Check:
        user, uid, primary = self._user()
        if uid == 0:
            return Check(section, name, OK, f"running as root: the {group} group does not matter")
        gid, members = self._group_members(group)
        if gid is None:
            return Check(section, name, FAIL if needed else WARN, f"there is no {group} group ({why})",
                         f"sudo groupadd {group} && sudo usermod -aG {group} {user}")
        listed = user in members or primary == gid
        active = gid in os.getgroups() or os.getegid() == gid if self.live else listed
        if listed and active:
            return Check(section, name, OK, f"{user} is in the {group} group")
        if listed:
            return Check(section, name, WARN, f"{user} was added to {group} but this session predates it",
                         "log out and back in (or reboot)")
        return Check(section, name, FAIL if needed else WARN, f"{user} is not in the {group} group ({why})",
                     f"sudo usermod -aG {group} {user}, then log out and back in")

    def _boot_config(self) -> str:
        return (self.read("/boot/firmware/config.txt") or self.read("/boot/config.txt") or "")

