"""``edge doctor``'s platform section: the Pi model, CPU, governor, temperature and throttling, OS,
Python, numpy and edge itself.
"""

from __future__ import annotations

import os
import platform
import re
import struct
import sys
from typing import Iterator

import edge
from edge.doctor.base import FAIL, OK, WARN, Check, DoctorBase, _version


class PlatformChecks(DoctorBase):
    """The ``platform`` section."""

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
            yield Check(s, "device", WARN,
                        f"{model}: not a Raspberry Pi; edge runs, but the Pi-specific advice below may not apply")
        else:
            yield Check(s, "device", WARN, "no device-tree model (/proc/device-tree/model): not a Raspberry Pi "
                        f"({platform.machine()} {platform.system()}); fine for development, the hardware checks below "
                        "say what is absent")
        cpuinfo = self.read("/proc/cpuinfo") or ""
        names = re.findall(r"^(?:model name|Hardware|Model)\s*:\s*(.+)$", cpuinfo, re.M)
        cores = len(re.findall(r"^processor\s*:", cpuinfo, re.M)) or os.cpu_count()
        bits = 8 * struct.calcsize("P")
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
                yield Check(s, "temperature", WARN, f"{celsius:.1f} °C: close to the 80 °C throttling point",
                            "improve cooling")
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
                yield Check(s, "power", WARN,
                            f"get_throttled={throttled.strip()}: under-voltage or throttling happened since boot",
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
            yield Check(s, "python", FAIL, py_text + ": edge needs Python >= 3.10",
                        "use the OS's python3 (Bookworm has 3.11) or pyenv")
        else:
            yield Check(s, "python", OK, py_text
                        + ("; tflite-runtime has no wheels above 3.11 (use ai-edge-litert)" if py >= (3, 12) else ""))
        numpy = _version("numpy")
        if numpy is None:
            yield Check(s, "numpy", FAIL, "numpy is not installed; edge needs it", "pip install numpy")
        else:
            yield Check(s, "numpy", OK, f"numpy {numpy}")
        yield Check(s, "edge", OK, f"edge {edge.__version__} at {os.path.dirname(os.path.abspath(edge.__file__))}")

