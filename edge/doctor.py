"""``edge doctor``: is this machine ready to run edge? Each item OK / warn / fail, with the fix.

Sections: platform (Pi model from the device tree, CPU, governor, temperature and throttling, OS,
Python, numpy), inference backends (ai-edge-litert, tflite-runtime and its numpy < 2 need, onnxruntime,
pycoral's Python limits), EdgeTPU (libedgetpu, the Coral's USB ids 1a6e:089a before its firmware is
loaded and 18d1:9302 after, PCIe /dev/apex_0, udev rules, plugdev), I2C buses and an MPU-6050 probe
(WHO_AM_I only: nothing is written), CAN interfaces and their state, the camera stack, the GPIO pin
factory, and real-time capability (SCHED_FIFO tried on a short-lived thread, rtprio and memlock limits,
PREEMPT_RT, isolated CPUs).

It only reads: ``/proc``, ``/sys``, ``/dev``, ``/etc/udev/rules.d``, ``/etc/group``, the boot config,
package metadata, resource limits; it runs ``ip``, ``vcgencmd`` and ``rpicam-hello --list-cameras``
when they exist. A missing file is a finding, never a crash; a check that fails unexpectedly is
reported as a warning naming the exception. Exit status 0, unless ``--strict`` and something failed (1).

Example::

    edge doctor                 # the table
    edge doctor --json          # every item as JSON
    edge doctor --no-probe      # do not touch the I2C buses or cameras

    checks = Doctor().run()     # from Python: a list of Check
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import platform
import re
import shutil
import socket
import subprocess
import sys
import threading
from dataclasses import asdict, dataclass
from typing import Any, Callable, Iterable, Iterator

OK, WARN, FAIL = "ok", "warn", "fail"
SECTIONS = ("platform", "backends", "edgetpu", "i2c", "can", "camera", "gpio", "realtime")

CORAL_USB_BOOT = ("1a6e", "089a")  # Global Unichip: the Coral USB Accelerator before its firmware is loaded
CORAL_USB_READY = ("18d1", "9302")  # Google: after the runtime has loaded the firmware (it re-enumerates)
UDEV_RULE = ('SUBSYSTEM=="usb",ATTRS{idVendor}=="1a6e",GROUP="plugdev"\n'
             'SUBSYSTEM=="usb",ATTRS{idVendor}=="18d1",GROUP="plugdev"')
MPU_ADDRESSES = (0x68, 0x69)
WHO_AM_I_REGISTER = 0x75
KNOWN_WHO_AM_I = {0x68: "MPU-6050", 0x70: "MPU-6500", 0x71: "MPU-9250", 0x73: "MPU-9255", 0x98: "ICM-20689",
                  0x12: "ICM-20602", 0x11: "ICM-20600"}
CAN_ARPHRD = "280"
CORAL_APT = ("echo 'deb https://packages.cloud.google.com/apt coral-edgetpu-stable main' | "
             "sudo tee /etc/apt/sources.list.d/coral-edgetpu.list; then add Google's apt key and "
             "sudo apt update && sudo apt install libedgetpu1-std")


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


def _major(version: str | None) -> int | None:
    m = re.match(r"(\d+)", version or "")
    return int(m.group(1)) if m else None


def _try_import(module: str) -> str | None:
    """None when ``module`` imports, else the error (one line)."""
    import importlib

    try:
        importlib.import_module(module)
    except Exception as exc:  # a broken install raises anything (ImportError, AttributeError, OSError...)
        return f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
    return None


class Doctor:
    """Runs the checks. ``root`` prefixes every file path (a mounted SD-card image, or a test tree; the
    Python, package, limit and scheduler checks still describe the running interpreter, and commands
    such as ``ip`` run only when ``root`` is ``/``). ``probe``: read WHO_AM_I on the I2C buses and list
    cameras. ``i2c_buses``: bus numbers to probe (default: every ``/dev/i2c-*``). ``open_i2c``:
    ``bus_number -> SMBus-like`` (default ``smbus2.SMBus``)."""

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
                checks.append(Check(section, "checks", WARN, f"could not complete these checks: {type(exc).__name__}: {exc}",
                                    "please report this with `edge doctor --json`"))
        return checks

    # -- platform ---------------------------------------------------------------------------------

    def device_model(self) -> str | None:
        for p in ("/proc/device-tree/model", "/sys/firmware/devicetree/base/model"):
            raw = self.read(p, binary=True)
            if raw:
                return raw.rstrip(b"\x00").decode(errors="replace").strip()
        return None

    def check_platform(self) -> Iterator[Check]:
        s = "platform"
        model = self.device_model()
        if model and model.startswith("Raspberry Pi"):
            yield Check(s, "device", OK, model)
        elif model:
            yield Check(s, "device", WARN, f"{model}: not a Raspberry Pi; edge runs, but the Pi-specific advice below may not apply")
        else:
            yield Check(s, "device", WARN, "no device-tree model (/proc/device-tree/model): not a Raspberry Pi "
                        f"({platform.machine()} {platform.system()}); fine for development, the hardware checks below say what is absent")
        cpuinfo = self.read("/proc/cpuinfo") or ""
        names = re.findall(r"^(?:model name|Hardware|Model)\s*:\s*(.+)$", cpuinfo, re.M)
        cores = len(re.findall(r"^processor\s*:", cpuinfo, re.M)) or os.cpu_count()
        bits = 8 * __import__("struct").calcsize("P")
        arch = platform.machine() if self.live else "?"
        detail = f"{names[0] if names else 'unknown CPU'}, {cores} cores, {arch}, {bits}-bit Python"
        if bits == 32 and model and "Raspberry Pi" in model:
            yield Check(s, "cpu", WARN, detail, "install the 64-bit Raspberry Pi OS: ai-edge-litert and onnxruntime "
                        "publish wheels for aarch64, not for 32-bit ARM")
        else:
            yield Check(s, "cpu", OK, detail)
        governor = self.read("/sys/devices/system/cpu/cpu0/cpufreq/scaling_governor")
        if governor is None:
            yield Check(s, "cpu governor", OK, "no cpufreq interface (fixed clock or a VM)")
        elif governor == "performance":
            yield Check(s, "cpu governor", OK, "performance")
        else:
            yield Check(s, "cpu governor", WARN, f"{governor}: clock changes add latency jitter to a fixed-rate loop",
                        "echo performance | sudo tee /sys/devices/system/cpu/cpu*/cpufreq/scaling_governor")
        temp = self.read("/sys/class/thermal/thermal_zone0/temp")
        if temp and temp.lstrip("-").isdigit():
            celsius = int(temp) / 1000.0
            if celsius >= 80:
                yield Check(s, "temperature", FAIL, f"{celsius:.1f} °C: the SoC throttles at 80-85 °C",
                            "add a heatsink or fan; a throttled CPU misses control deadlines")
            elif celsius >= 70:
                yield Check(s, "temperature", WARN, f"{celsius:.1f} °C: close to the 80 °C throttling point", "improve cooling")
            else:
                yield Check(s, "temperature", OK, f"{celsius:.1f} °C")
        throttled = self.command("vcgencmd", "get_throttled")
        if throttled:
            m = re.search(r"0x([0-9a-fA-F]+)", throttled)
            bits_set = int(m.group(1), 16) if m else 0
            if bits_set & 0x5:
                yield Check(s, "power", FAIL, f"get_throttled={throttled.strip()}: under-voltage or throttling now",
                            "use the official supply (5 V 3 A for a Pi 4, 5 A for a Pi 5) and short, thick cables")
            elif bits_set & 0x50000:
                yield Check(s, "power", WARN, f"get_throttled={throttled.strip()}: under-voltage or throttling happened since boot",
                            "check the power supply under load (motors on a separate supply)")
            else:
                yield Check(s, "power", OK, "no under-voltage or throttling since boot")
        release = self.read("/etc/os-release") or ""
        pretty = re.search(r'^PRETTY_NAME="?([^"\n]+)"?', release, re.M)
        kernel = platform.release() if self.live else (self.read("/proc/sys/kernel/osrelease") or "?")
        yield Check(s, "os", OK, f"{pretty.group(1) if pretty else 'unknown OS'}, kernel {kernel}")
        py = sys.version_info
        py_text = f"Python {platform.python_version()} ({sys.executable})"
        if py < (3, 10):
            yield Check(s, "python", FAIL, py_text + ": edge needs Python >= 3.10", "use the OS's python3 (Bookworm has 3.11) or pyenv")
        else:
            yield Check(s, "python", OK, py_text + ("; tflite-runtime has no wheels above 3.11 (use ai-edge-litert)" if py >= (3, 12) else ""))
        numpy = _version("numpy")
        if numpy is None:
            yield Check(s, "numpy", FAIL, "numpy is not installed; edge needs it", "pip install numpy")
        else:
            yield Check(s, "numpy", OK, f"numpy {numpy}")
        from edge import __version__

        yield Check(s, "edge", OK, f"edge {__version__} at {os.path.dirname(os.path.abspath(__file__))}")

    # -- inference backends -----------------------------------------------------------------------

    def check_backends(self) -> Iterator[Check]:
        s = "backends"
        numpy_major = _major(_version("numpy"))
        usable = []
        litert = _version("ai-edge-litert")
        if litert is not None:
            err = _try_import("ai_edge_litert.interpreter")
            if err:
                yield Check(s, "ai-edge-litert", FAIL, f"ai-edge-litert {litert} is installed but does not import: {err}",
                            "pip install --force-reinstall ai-edge-litert")
            else:
                usable.append(f"TFLite via ai-edge-litert {litert}")
                yield Check(s, "ai-edge-litert", OK, f"ai-edge-litert {litert} (the TFLite interpreter edge prefers)")
        else:
            yield Check(s, "ai-edge-litert", OK if _version("tflite-runtime") else WARN,
                        "not installed (the successor of tflite-runtime, works with numpy 2)",
                        "" if _version("tflite-runtime") else "pip install 'edge-robotics[tflite]'")
        legacy = _version("tflite-runtime")
        if legacy is not None:
            err = _try_import("tflite_runtime.interpreter")
            if numpy_major is not None and numpy_major >= 2 and _major(legacy) is not None and legacy < "2.15":
                yield Check(s, "tflite-runtime", FAIL if litert is None else WARN,
                            f"tflite-runtime {legacy} was built against numpy 1.x, but numpy {_version('numpy')} is installed"
                            + (f" ({err})" if err else ""),
                            "pip install 'numpy<2', or replace it with its successor: pip uninstall tflite-runtime && "
                            "pip install ai-edge-litert")
            elif err:
                yield Check(s, "tflite-runtime", FAIL, f"tflite-runtime {legacy} does not import: {err}",
                            "pip install --force-reinstall tflite-runtime (Python <= 3.11) or use ai-edge-litert")
            else:
                usable.append(f"TFLite via tflite-runtime {legacy}")
                yield Check(s, "tflite-runtime", OK, f"tflite-runtime {legacy} (the last release is 2.14; ai-edge-litert succeeds it)")
        else:
            yield Check(s, "tflite-runtime", OK, "not installed (not needed with ai-edge-litert; it needs numpy < 2 and Python <= 3.11)")
        ort = _version("onnxruntime")
        if ort is not None:
            err = _try_import("onnxruntime")
            if err:
                yield Check(s, "onnxruntime", FAIL, f"onnxruntime {ort} does not import: {err}", "pip install --force-reinstall onnxruntime")
            else:
                import onnxruntime

                usable.append(f"ONNX via onnxruntime {ort}")
                yield Check(s, "onnxruntime", OK, f"onnxruntime {ort}, providers {onnxruntime.get_available_providers()}")
        else:
            yield Check(s, "onnxruntime", OK if usable else WARN, "not installed (runs the FP32/INT8 ONNX artifacts)",
                        "" if usable else "pip install 'edge-robotics[onnx]'")
        if usable:
            yield Check(s, "inference", OK, "edge.runtime can run: " + "; ".join(usable))
        else:
            yield Check(s, "inference", FAIL, "no inference backend imports: no bundle can run here",
                        "pip install 'edge-robotics[tflite]' (or [onnx])")
        pycoral = _version("pycoral")
        if pycoral is not None:
            limits = "" if sys.version_info < (3, 10) else (
                f"; its official wheels cover Python 3.6-3.9 only, so this is an unofficial build for {platform.python_version()}")
            yield Check(s, "pycoral", OK if not limits else WARN, f"pycoral {pycoral}{limits}",
                        "" if not limits else "edge does not need pycoral: it loads libedgetpu through TFLite's load_delegate")
        else:
            yield Check(s, "pycoral", OK, "not installed and not needed: edge loads libedgetpu.so.1 through TFLite's load_delegate "
                        "(pycoral 2.0's wheels stop at Python 3.9 and pin tflite-runtime 2.5)")

    # -- EdgeTPU ----------------------------------------------------------------------------------

    def _dpkg_versions(self, names: Iterable[str]) -> dict[str, str]:
        text = self.read("/var/lib/dpkg/status") or ""
        found = {}
        for block in text.split("\n\n"):
            pkg = re.search(r"^Package: (\S+)", block, re.M)
            if pkg and pkg.group(1) in names and "install ok installed" in block:
                ver = re.search(r"^Version: (\S+)", block, re.M)
                found[pkg.group(1)] = ver.group(1) if ver else "?"
        return found

    def _usb_devices(self) -> list[dict[str, str]]:
        devices = []
        for d in self.glob("/sys/bus/usb/devices/*"):
            vendor, product = self.read(d + "/idVendor"), self.read(d + "/idProduct")
            if vendor and product:
                devices.append({"path": d, "id": f"{vendor.lower()}:{product.lower()}", "speed": self.read(d + "/speed") or "?"})
        return devices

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

    def check_edgetpu(self) -> Iterator[Check]:
        s = "edgetpu"
        libs = [p for pattern in ("/usr/lib/*/libedgetpu.so.1*", "/usr/lib/libedgetpu.so.1*", "/usr/local/lib/libedgetpu.so.1*",
                                  "/usr/local/lib/*/libedgetpu.so.1*") for p in self.glob(pattern)]
        packages = self._dpkg_versions(("libedgetpu1-std", "libedgetpu1-max", "libedgetpu1-legacy-std", "libedgetpu1-legacy-max"))
        usb = self._usb_devices()
        boot = [d for d in usb if d["id"] == ":".join(CORAL_USB_BOOT)]
        ready = [d for d in usb if d["id"] == ":".join(CORAL_USB_READY)]
        apex = self.glob("/dev/apex_*")
        self._coral_present = bool(boot or ready or apex)
        if libs:
            pkg = ", ".join(f"{k} {v}" for k, v in packages.items()) or "not from a Debian package"
            yield Check(s, "libedgetpu", OK, f"{libs[0]} ({pkg})" + ("; -max runs the TPU at full clock and hot" if any("max" in k for k in packages) else ""))
        else:
            yield Check(s, "libedgetpu", FAIL if self._coral_present else WARN,
                        "libedgetpu.so.1 is not installed" + ("" if self._coral_present else
                                                              "; the runtime will run the CPU INT8 artifact"), CORAL_APT)
        for d in boot:
            yield Check(s, "coral usb", OK, f"Coral USB Accelerator at {d['path']} ({d['id']}: firmware not loaded yet; the "
                        f"runtime loads it when a model first runs and the device re-enumerates as {':'.join(CORAL_USB_READY)})")
        for d in ready:
            yield Check(s, "coral usb", OK, f"Coral USB Accelerator at {d['path']} ({d['id']}: firmware loaded)")
        for d in boot + ready:
            if d["speed"] not in ("5000", "10000", "20000", "?"):
                yield Check(s, "coral usb speed", WARN, f"{d['path']} runs at {d['speed']} Mb/s (USB 2): inference is several times slower",
                            "plug the Coral into a USB 3 (blue) port with a USB 3 cable")
        for a in apex:
            access = os.access(self.path(a), os.R_OK | os.W_OK)
            yield Check(s, "coral pcie", OK if access else FAIL, f"{a} (PCIe/M.2 EdgeTPU, gasket/apex driver)" +
                        ("" if access else ": not accessible for this user"),
                        "" if access else "add the udev rule SUBSYSTEM==\"apex\", MODE=\"0660\", GROUP=\"apex\" and join the apex group")
        if not self._coral_present:
            yield Check(s, "coral", WARN, f"no Coral found (USB {':'.join(CORAL_USB_BOOT)} or {':'.join(CORAL_USB_READY)}, "
                        "or /dev/apex_0); bundles run their CPU INT8 artifact",
                        "plug in the Coral USB Accelerator; lsusb should then list 1a6e:089a")
        rules = []
        for pattern in ("/etc/udev/rules.d/*.rules", "/lib/udev/rules.d/*.rules", "/usr/lib/udev/rules.d/*.rules"):
            for f in self.glob(pattern):
                text = (self.read(f) or "").lower()
                ids = {v for v in ("1a6e", "18d1") if re.search(r'idvendor\}?=="?' + v, text)}
                if ids:
                    rules.append((f, ids))
        covered = set().union(*(ids for _, ids in rules)) if rules else set()
        if covered >= {"1a6e", "18d1"}:
            yield Check(s, "udev rules", OK, "Coral USB ids have udev rules: " + ", ".join(f for f, _ in rules))
        else:
            missing = sorted({"1a6e", "18d1"} - covered)
            yield Check(s, "udev rules", FAIL if (boot or ready) else WARN,
                        f"no udev rule gives the plugdev group access to USB vendor(s) {missing}"
                        + (" (the Coral then fails with 'Failed to load delegate' unless run as root)" if (boot or ready) else ""),
                        "sudo tee /etc/udev/rules.d/99-edgetpu-accelerator.rules <<'EOF'\n" + UDEV_RULE +
                        "\nEOF\nsudo udevadm control --reload-rules && sudo udevadm trigger, then replug the Coral")
        yield self._group_check(s, "plugdev", "plugdev", "the Coral's udev rules grant access to it", bool(boot or ready))

    # -- I2C --------------------------------------------------------------------------------------

    def _boot_config(self) -> str:
        return (self.read("/boot/firmware/config.txt") or self.read("/boot/config.txt") or "")

    def check_i2c(self) -> Iterator[Check]:
        s = "i2c"
        buses = self.glob("/dev/i2c-*")
        if not buses:
            enabled = re.search(r"^\s*dtparam=i2c(_arm)?=on", self._boot_config(), re.M)
            yield Check(s, "buses", WARN, "no I2C bus (/dev/i2c-*)" + ("; config.txt enables it: reboot, or load i2c-dev" if enabled else ""),
                        "sudo raspi-config nonint do_i2c 0 (or dtparam=i2c_arm=on in /boot/firmware/config.txt), then reboot")
            return
        blocked = [b for b in buses if not os.access(self.path(b), os.R_OK | os.W_OK)]
        yield Check(s, "buses", OK if not blocked else FAIL, ", ".join(buses) + (f"; not accessible: {blocked}" if blocked else ""),
                    "" if not blocked else "sudo usermod -aG i2c $USER, then log out and back in")
        if not self.probe:
            yield Check(s, "mpu-6050", OK, "not probed (--no-probe)")
            return
        numbers = self.i2c_buses if self.i2c_buses is not None else sorted(int(b.rsplit("-", 1)[1]) for b in buses if b.rsplit("-", 1)[1].isdigit())
        opener = self.open_i2c
        if opener is None:
            if not self.live:
                yield Check(s, "mpu-6050", OK, f"not probed (the buses of {self.root} are not this machine's)")
                return
            try:
                from smbus2 import SMBus
            except ImportError:
                yield Check(s, "mpu-6050", WARN, "smbus2 is not installed, so the MPU-6050 was not probed",
                            "pip install 'edge-robotics[drivers]'")
                return
            opener = SMBus
        found, odd, errors = [], [], []
        for n in numbers:
            try:
                bus = opener(n)
            except OSError as exc:
                errors.append(f"/dev/i2c-{n}: {exc}")
                continue
            try:
                for address in MPU_ADDRESSES:
                    try:
                        who = bus.read_byte_data(address, WHO_AM_I_REGISTER)
                    except OSError:
                        continue  # no ACK: nothing at this address
                    if who == 0x68:
                        found.append(f"MPU-6050 at 0x{address:02x} on /dev/i2c-{n} (WHO_AM_I 0x68)")
                    else:
                        part = KNOWN_WHO_AM_I.get(who, "not an MPU-6050 (0x68 is also where DS1307/DS3231 clocks sit)")
                        odd.append(f"0x{address:02x} on /dev/i2c-{n} answers WHO_AM_I 0x{who:02x}: {part}")
            finally:
                close = getattr(bus, "close", None)
                if close is not None:
                    close()
        if found:
            yield Check(s, "mpu-6050", OK, "; ".join(found + odd))
        elif odd:
            yield Check(s, "mpu-6050", WARN, "; ".join(odd), "edge's MPU6050 driver expects WHO_AM_I 0x68; check the part number")
        else:
            yield Check(s, "mpu-6050", WARN, f"no MPU-6050 answers at 0x68/0x69 on bus(es) {numbers}" +
                        (f" ({'; '.join(errors)})" if errors else ""),
                        "check the wiring: VCC to 3.3 V (pin 1), GND (pin 6), SDA to GPIO2 (pin 3), SCL to GPIO3 (pin 5); "
                        "AD0 low gives 0x68; `i2cdetect -y 1` lists what answers")

    # -- CAN --------------------------------------------------------------------------------------

    def check_can(self) -> Iterator[Check]:
        s = "can"
        interfaces = [os.path.basename(p) for p in self.glob("/sys/class/net/*") if self.read(p + "/type") == CAN_ARPHRD]
        pycan = _version("python-can")
        if pycan is None:
            yield Check(s, "python-can", WARN, "python-can is not installed", "pip install 'edge-robotics[drivers]'")
        else:
            yield Check(s, "python-can", OK, f"python-can {pycan}" + (f", cantools {_version('cantools')}" if _version("cantools") else ""))
        if not interfaces:
            yield Check(s, "interfaces", WARN, "no SocketCAN interface",
                        "for an MCP2515 HAT add dtoverlay=mcp2515-can0,oscillator=16000000,interrupt=25 to config.txt and "
                        "reboot; without hardware: sudo modprobe vcan && sudo ip link add dev vcan0 type vcan && sudo ip link set up vcan0")
            return
        for name in interfaces:
            operstate = self.read(f"/sys/class/net/{name}/operstate") or "unknown"
            virtual = not self.exists(f"/sys/class/net/{name}/device")
            info = self._ip_details(name)
            kind = info.get("kind") or ("vcan" if virtual else "can")
            state = info.get("state")
            bitrate = info.get("bitrate")
            flags = self.read(f"/sys/class/net/{name}/flags")
            up = operstate in ("up", "unknown") and (flags is None or int(flags, 16) & 0x1)
            desc = f"{name} ({kind}): {operstate}" + (f", {bitrate // 1000} kbit/s" if bitrate else "") + (f", {state}" if state else "")
            if not up:
                yield Check(s, name, WARN, desc, f"sudo ip link set {name} up type can bitrate 500000" if kind == "can" else f"sudo ip link set up {name}")
            elif state == "BUS-OFF":
                yield Check(s, name, FAIL, desc + ": the controller stopped after too many errors",
                            f"fix the bus (termination, bitrate, wiring), then sudo ip link set {name} type can restart-ms 100")
            elif state in ("ERROR-WARNING", "ERROR-PASSIVE"):
                yield Check(s, name, WARN, desc + ": the bus sees errors",
                            "check 120 Ω termination at both ends, the bitrate and CAN-H/CAN-L wiring")
            else:
                yield Check(s, name, OK, desc)

    def _ip_details(self, name: str) -> dict[str, Any]:
        out = self.command("ip", "-details", "-json", "link", "show", name)
        if not out:
            return {}
        try:
            info = json.loads(out)[0].get("linkinfo", {})
        except (ValueError, IndexError, AttributeError):
            return {}
        data = info.get("info_data", {}) or {}
        return {"kind": info.get("info_kind"), "state": data.get("state"),
                "bitrate": (data.get("bittiming") or {}).get("bitrate")}

    # -- camera -----------------------------------------------------------------------------------

    def check_camera(self) -> Iterator[Check]:
        s = "camera"
        picam = _version("picamera2")
        libcamera = self.glob("/usr/lib/*/libcamera.so*") + self.glob("/usr/lib/libcamera.so*") + self.glob("/usr/local/lib/*/libcamera.so*")
        if picam is not None:
            err = _try_import("picamera2") if self.live else None
            yield Check(s, "picamera2", FAIL if err else OK, f"picamera2 {picam}" + (f" does not import: {err}" if err else ""),
                        "sudo apt install python3-picamera2 (and create the venv with --system-site-packages)" if err else "")
        else:
            yield Check(s, "picamera2", WARN, "picamera2 is not installed (the Pi camera source)",
                        "on a Pi: sudo apt install python3-picamera2, and create the venv with --system-site-packages")
        if libcamera:
            yield Check(s, "libcamera", OK, libcamera[0])
        else:
            yield Check(s, "libcamera", WARN, "libcamera is not installed (picamera2 needs it)", "sudo apt install libcamera-apps (Raspberry Pi OS)")
        config = self._boot_config()
        if re.search(r"^\s*start_x\s*=\s*1", config, re.M):
            yield Check(s, "camera stack", WARN, "the legacy camera stack is enabled (start_x=1): libcamera/picamera2 cannot use the camera",
                        "remove start_x=1 and set camera_auto_detect=1 in config.txt, then reboot")
        lister = next((c for c in ("rpicam-hello", "libcamera-hello") if shutil.which(c)), None) if self.live and self.probe else None
        if lister:
            out = self.command(lister, "--list-cameras") or ""
            cams = re.findall(r"^\s*\d+\s*:\s*(.+)$", out, re.M)
            yield Check(s, "cameras", OK if cams else WARN, "; ".join(cams) if cams else f"{lister} --list-cameras found none",
                        "" if cams else "check the ribbon cable (contacts towards the board's HDMI side on a Pi 4) and camera_auto_detect=1")
        video = self.glob("/dev/video*")
        cv2 = _first_version("opencv-python-headless", "opencv-python", "opencv-contrib-python")
        detail = (f"{len(video)} V4L2 device(s): {', '.join(video[:6])}" if video else "no /dev/video* device") + \
                 (f"; OpenCV {cv2[1]} ({cv2[0]}) can read USB cameras and files" if cv2[0] else "; OpenCV is not installed")
        yield Check(s, "video devices", OK if video or cv2[0] else WARN, detail,
                    "" if video or cv2[0] else "pip install 'edge-robotics[drivers]' for the OpenCV source")

    # -- GPIO -------------------------------------------------------------------------------------

    def check_gpio(self) -> Iterator[Check]:
        s = "gpio"
        from importlib.util import find_spec

        gz = _version("gpiozero")
        if gz is None:
            yield Check(s, "gpiozero", WARN, "gpiozero is not installed (drives the L298N)", "pip install 'edge-robotics[drivers]'")
        else:
            yield Check(s, "gpiozero", OK, f"gpiozero {gz}")

        def importable(module: str) -> bool:
            try:
                return find_spec(module) is not None
            except (ImportError, ValueError):
                return False

        chips = self.glob("/dev/gpiochip*")
        forced = os.environ.get("GPIOZERO_PIN_FACTORY")
        libraries = [(name, module) for name, module in (("lgpio", "lgpio"), ("rpigpio", "RPi.GPIO"), ("pigpio", "pigpio"))
                     if importable(module)]
        if forced:
            yield Check(s, "pin factory", OK if forced != "mock" else WARN,
                        f"GPIOZERO_PIN_FACTORY={forced}" + (": pins are simulated, nothing moves" if forced == "mock" else ""))
        elif libraries:
            name = libraries[0][0]
            extra = ""
            if name == "pigpio" and self.live:
                try:
                    socket.create_connection(("127.0.0.1", 8888), 0.2).close()
                except OSError:
                    extra = ": but the pigpiod daemon is not running (sudo systemctl enable --now pigpiod)"
            yield Check(s, "pin factory", OK if not extra else WARN,
                        f"gpiozero will use {name} (found: {', '.join(n for n, _ in libraries)}){extra}")
        elif chips:
            yield Check(s, "pin factory", WARN, "none of lgpio, RPi.GPIO, pigpio is installed: gpiozero falls back to its "
                        "native factory (no hardware PWM)", "sudo apt install python3-lgpio (or pip install lgpio)")
        else:
            yield Check(s, "pin factory", WARN, "no GPIO on this machine (no /dev/gpiochip*, no pin library): motor code "
                        "needs gpiozero's mock factory here (GPIOZERO_PIN_FACTORY=mock), as the tests use")
        if chips:
            blocked = [c for c in chips if not os.access(self.path(c), os.R_OK | os.W_OK)]
            yield Check(s, "gpiochips", OK if not blocked else FAIL, ", ".join(chips) + (f"; not accessible: {blocked}" if blocked else ""),
                        "" if not blocked else "sudo usermod -aG gpio $USER, then log out and back in")

    # -- real time --------------------------------------------------------------------------------

    @staticmethod
    def try_sched_fifo(priority: int = 1) -> tuple[bool, str]:
        """Try SCHED_FIFO on a short-lived thread (Linux: pid 0 is the calling thread); nothing else changes."""
        if not hasattr(os, "sched_setscheduler"):
            return False, f"this platform ({sys.platform}) has no sched_setscheduler"
        result: list[tuple[bool, str]] = []

        def attempt() -> None:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            except PermissionError:
                result.append((False, "permission denied"))
                return
            except OSError as exc:
                result.append((False, str(exc)))
                return
            try:
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            except OSError:
                pass  # the thread ends now anyway
            result.append((True, "allowed"))

        t = threading.Thread(target=attempt, name="edge-doctor-fifo", daemon=True)
        t.start()
        t.join(5.0)
        return result[0] if result else (False, "the test thread did not finish")

    def check_realtime(self) -> Iterator[Check]:
        s = "realtime"
        import resource

        uid = os.geteuid()
        allowed, why = self.try_sched_fifo()
        if hasattr(os, "sched_get_priority_max"):
            span = f"priorities {os.sched_get_priority_min(os.SCHED_FIFO)}..{os.sched_get_priority_max(os.SCHED_FIFO)}"
        else:  # pragma: no cover - not Linux
            span = "no priorities"
        user = self._user()[0]
        if allowed:
            yield Check(s, "sched_fifo", OK, f"SCHED_FIFO allowed ({span}); the control loop can run real-time")
        else:
            yield Check(s, "sched_fifo", WARN, f"SCHED_FIFO refused: {why}; the control loop will run at normal priority",
                        f"echo '@realtime - rtprio 90' | sudo tee /etc/security/limits.d/99-realtime.conf; sudo groupadd -f realtime; "
                        f"sudo usermod -aG realtime {user}; log in again (or: sudo setcap cap_sys_nice+ep "
                        f"$(readlink -f {sys.executable}))")
        soft, hard = resource.getrlimit(resource.RLIMIT_RTPRIO)
        fmt = lambda v: "unlimited" if v == resource.RLIM_INFINITY else str(v)  # noqa: E731
        if uid == 0 or soft > 0:
            yield Check(s, "rtprio limit", OK, f"soft {fmt(soft)}, hard {fmt(hard)}" + (" (root is not bound by it)" if uid == 0 else ""))
        else:
            yield Check(s, "rtprio limit", WARN, f"soft {fmt(soft)}, hard {fmt(hard)}: an unprivileged SCHED_FIFO needs rtprio > 0",
                        "see sched_fifo's fix (limits.d rtprio 90)")
        soft, hard = resource.getrlimit(resource.RLIMIT_MEMLOCK)
        mib = lambda v: "unlimited" if v == resource.RLIM_INFINITY else f"{v / 2**20:g} MiB"  # noqa: E731
        enough = soft == resource.RLIM_INFINITY or soft >= 256 * 2**20
        if uid == 0 or enough:
            yield Check(s, "memlock limit", OK, f"soft {mib(soft)}, hard {mib(hard)}" + (" (root may lock beyond it)" if uid == 0 and not enough else ""))
        else:
            yield Check(s, "memlock limit", WARN, f"soft {mib(soft)}, hard {mib(hard)}: mlockall() of a process with a model loaded "
                        "will fail, so page faults can stall cycles",
                        "add '@realtime - memlock unlimited' to /etc/security/limits.d/99-realtime.conf")
        rt_flag = self.read("/sys/kernel/realtime")
        version = platform.version() if self.live else (self.read("/proc/sys/kernel/version") or "")
        if rt_flag == "1" or "PREEMPT_RT" in version:
            yield Check(s, "kernel", OK, f"PREEMPT_RT kernel ({version.strip()[:60]})")
        elif "PREEMPT" in version:
            yield Check(s, "kernel", WARN, f"preemptible but not PREEMPT_RT ({version.strip()[:60]}): fine for 50-100 Hz loops "
                        "with SCHED_FIFO, worst-case latency in the hundreds of µs",
                        "for tighter deadlines boot a PREEMPT_RT kernel (CONFIG_PREEMPT_RT, mainline since 6.12)")
        else:
            yield Check(s, "kernel", WARN, f"not a preemptible kernel ({version.strip()[:60] or 'unknown'}): latency spikes of milliseconds are possible",
                        "use a PREEMPT or PREEMPT_RT kernel")
        isolated = self.read("/sys/devices/system/cpu/isolated")
        yield Check(s, "isolated cpus", OK, f"CPUs {isolated} are isolated for the control loop" if isolated else
                    "none (optional: isolcpus=3 in cmdline.txt keeps one core for the control loop; pin it with RealtimeOptions(cpus={3}))")


# --------------------------------------------------------------------------------------------------
# Report and command line
# --------------------------------------------------------------------------------------------------


def summary(checks: Iterable[Check]) -> dict[str, int]:
    counts = {OK: 0, WARN: 0, FAIL: 0}
    for c in checks:
        counts[c.status] += 1
    return counts


def format_report(checks: list[Check]) -> str:
    label = {OK: "ok  ", WARN: "WARN", FAIL: "FAIL"}
    width = max((len(c.name) for c in checks), default=8)
    lines = [f"edge doctor on {socket.gethostname()}"]
    section = None
    for c in checks:
        if c.section != section:
            section = c.section
            lines.append(f"\n{section}")
        lines.append(f"  {label[c.status]}  {c.name.ljust(width)}  {c.detail}")
        if c.fix and c.status != OK:
            pad = " " * (10 + width)
            for i, line in enumerate(c.fix.splitlines()):
                lines.append(f"{pad}{'fix: ' if i == 0 else '     '}{line}")
    n = summary(checks)
    lines.append(f"\n{n[OK]} ok, {n[WARN]} warnings, {n[FAIL]} failures")
    return "\n".join(lines)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print every check as JSON")
    p.add_argument("--strict", action="store_true", help="exit 1 when any check fails")
    p.add_argument("--no-probe", action="store_true", help="do not read the I2C buses or list cameras")
    p.add_argument("--i2c-bus", type=int, action="append", default=None, metavar="N", help="probe only this bus (repeatable)")
    p.add_argument("--section", action="append", choices=SECTIONS, default=None, help="run only this section (repeatable)")
    p.add_argument("--root", default="/", help="read files under this directory instead of / (a mounted SD card); "
                   "Python, packages and limits are still this machine's")


def run(args: argparse.Namespace) -> int:
    doctor = Doctor(args.root, probe=not args.no_probe, i2c_buses=args.i2c_bus)
    checks = doctor.run(args.section or SECTIONS)
    if args.json:
        print(json.dumps({"host": socket.gethostname(), "root": doctor.root, "summary": summary(checks),
                          "checks": [c.to_dict() for c in checks]}, indent=2))
    else:
        print(format_report(checks))
    return 1 if args.strict and summary(checks)[FAIL] else 0
