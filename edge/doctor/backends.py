"""``edge doctor``'s inference sections: the backends (ai-edge-litert, tflite-runtime and its numpy < 2
need, onnxruntime, pycoral's Python limits) and the EdgeTPU (libedgetpu, the Coral's USB ids 1a6e:089a
before its firmware is loaded and 18d1:9302 after, PCIe /dev/apex_0, udev rules, plugdev).
"""

from __future__ import annotations

import importlib
import os
import platform
import re
import sys
from typing import Callable, Iterable, Iterator

from edge.doctor.base import FAIL, OK, WARN, Check, DoctorBase, _release, _try_import, _version

CORAL_USB_BOOT = ("1a6e", "089a")  # Global Unichip: the Coral USB Accelerator before its firmware is loaded
CORAL_USB_READY = ("18d1", "9302")  # Google: after the runtime has loaded the firmware (it re-enumerates)
UDEV_RULE = ('SUBSYSTEM=="usb",ATTRS{idVendor}=="1a6e",GROUP="plugdev"\n'
             'SUBSYSTEM=="usb",ATTRS{idVendor}=="18d1",GROUP="plugdev"')
CORAL_APT = ("echo 'deb https://packages.cloud.google.com/apt coral-edgetpu-stable main' | "
             "sudo tee /etc/apt/sources.list.d/coral-edgetpu.list; then add Google's apt key and "
             "sudo apt update && sudo apt install libedgetpu1-std")


def _imported_backend(section: str, dist: str, version: str, module: str, kind: str, usable: list[str],
                      broken: str, ok_detail: Callable[[], str]) -> Check:
    """An installed backend: FAIL (reinstall) when ``module`` does not import, else OK, and
    ``"<kind> via <dist> <version>"`` joins ``usable``."""
    err = _try_import(module)
    if err:
        return Check(section, dist, FAIL, f"{dist} {version} {broken}: {err}", f"pip install --force-reinstall {dist}")
    usable.append(f"{kind} via {dist} {version}")
    return Check(section, dist, OK, ok_detail())


class InferenceChecks(DoctorBase):
    """The ``backends`` and ``edgetpu`` sections."""

    def check_backends(self) -> Iterator[Check]:
        s = "backends"
        usable: list[str] = []  # "TFLite via ai-edge-litert 2.4.1"... for each backend that imports
        litert = _version("ai-edge-litert")
        if litert is not None:
            yield _imported_backend(s, "ai-edge-litert", litert, "ai_edge_litert.interpreter", "TFLite", usable,
                                    "is installed but does not import",
                                    lambda: f"ai-edge-litert {litert} (the TFLite interpreter edge prefers)")
        else:
            yield Check(s, "ai-edge-litert", OK if _version("tflite-runtime") else WARN,
                        "not installed (the successor of tflite-runtime, works with numpy 2)",
                        "" if _version("tflite-runtime") else "pip install 'edge-robotics[tflite]'")
        yield self._tflite_runtime_check(s, litert, usable)
        ort = _version("onnxruntime")
        if ort is not None:
            yield _imported_backend(s, "onnxruntime", ort, "onnxruntime", "ONNX", usable, "does not import",
                                    lambda: f"onnxruntime {ort}, providers "
                                            f"{importlib.import_module('onnxruntime').get_available_providers()}")
        else:
            yield Check(s, "onnxruntime", OK if usable else WARN, "not installed (runs the FP32/INT8 ONNX artifacts)",
                        "" if usable else "pip install 'edge-robotics[onnx]'")
        if usable:
            yield Check(s, "inference", OK, "edge.runtime can run: " + "; ".join(usable))
        else:
            yield Check(s, "inference", FAIL, "no inference backend imports: no bundle can run here",
                        "pip install 'edge-robotics[tflite]' (or [onnx])")
        yield self._pycoral_check(s)

    @staticmethod
    def _tflite_runtime_check(s: str, litert: str | None, usable: list[str]) -> Check:
        """tflite-runtime, which was built against numpy 1.x up to its last release (2.14)."""
        legacy = _version("tflite-runtime")
        if legacy is None:
            return Check(s, "tflite-runtime", OK,
                         "not installed (not needed with ai-edge-litert; it needs numpy < 2 and Python <= 3.11)")
        numpy_release = _release(_version("numpy"))
        err = _try_import("tflite_runtime.interpreter")
        if numpy_release >= (2,) and () < _release(legacy) < (2, 15):
            return Check(s, "tflite-runtime", FAIL if litert is None else WARN,
                         f"tflite-runtime {legacy} was built against numpy 1.x, but numpy {_version('numpy')} is "
                         "installed" + (f" ({err})" if err else ""),
                         "pip install 'numpy<2', or replace it with its successor: pip uninstall tflite-runtime && "
                         "pip install ai-edge-litert")
        if err:
            return Check(s, "tflite-runtime", FAIL, f"tflite-runtime {legacy} does not import: {err}",
                         "pip install --force-reinstall tflite-runtime (Python <= 3.11) or use ai-edge-litert")
        usable.append(f"TFLite via tflite-runtime {legacy}")
        return Check(s, "tflite-runtime", OK,
                     f"tflite-runtime {legacy} (the last release is 2.14; ai-edge-litert succeeds it)")

    @staticmethod
    def _pycoral_check(s: str) -> Check:
        pycoral = _version("pycoral")
        if pycoral is None:
            return Check(s, "pycoral", OK, "not installed and not needed: edge loads libedgetpu.so.1 through TFLite's "
                         "load_delegate (pycoral 2.0's wheels stop at Python 3.9 and pin tflite-runtime 2.5)")
        limits = "" if sys.version_info < (3, 10) else (
            "; its official wheels cover Python 3.6-3.9 only, so this is an unofficial build for "
            f"{platform.python_version()}")
        return Check(s, "pycoral", OK if not limits else WARN, f"pycoral {pycoral}{limits}",
                     "" if not limits else "edge does not need pycoral: it loads libedgetpu through TFLite's "
                     "load_delegate")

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
                devices.append({"path": d, "id": f"{vendor.lower()}:{product.lower()}",
                                "speed": self.read(d + "/speed") or "?"})
        return devices

    def check_edgetpu(self) -> Iterator[Check]:
        s = "edgetpu"
        libs = [p for pattern in ("/usr/lib/*/libedgetpu.so.1*", "/usr/lib/libedgetpu.so.1*",
                                  "/usr/local/lib/libedgetpu.so.1*",
                                  "/usr/local/lib/*/libedgetpu.so.1*") for p in self.glob(pattern)]
        packages = self._dpkg_versions(("libedgetpu1-std", "libedgetpu1-max", "libedgetpu1-legacy-std",
                                        "libedgetpu1-legacy-max"))
        usb = self._usb_devices()
        boot = [d for d in usb if d["id"] == ":".join(CORAL_USB_BOOT)]
        ready = [d for d in usb if d["id"] == ":".join(CORAL_USB_READY)]
        apex = self.glob("/dev/apex_*")
        self._coral_present = bool(boot or ready or apex)
        if libs:
            pkg = ", ".join(f"{k} {v}" for k, v in packages.items()) or "not from a Debian package"
            yield Check(s, "libedgetpu", OK, f"{libs[0]} ({pkg})"
                        + ("; -max runs the TPU at full clock and hot" if any("max" in k for k in packages) else ""))
        else:
            yield Check(s, "libedgetpu", FAIL if self._coral_present else WARN,
                        "libedgetpu.so.1 is not installed"
                        + ("" if self._coral_present else "; the runtime will run the CPU INT8 artifact"), CORAL_APT)
        for d in boot:
            yield Check(s, "coral usb", OK,
                        f"Coral USB Accelerator at {d['path']} ({d['id']}: firmware not loaded yet; the "
                        "runtime loads it when a model first runs and the device re-enumerates as "
                        f"{':'.join(CORAL_USB_READY)})")
        for d in ready:
            yield Check(s, "coral usb", OK, f"Coral USB Accelerator at {d['path']} ({d['id']}: firmware loaded)")
        for d in boot + ready:
            if d["speed"] not in ("5000", "10000", "20000", "?"):
                yield Check(s, "coral usb speed", WARN,
                            f"{d['path']} runs at {d['speed']} Mb/s (USB 2): inference is several times slower",
                            "plug the Coral into a USB 3 (blue) port with a USB 3 cable")
        for a in apex:
            access = os.access(self.path(a), os.R_OK | os.W_OK)
            yield Check(s, "coral pcie", OK if access else FAIL, f"{a} (PCIe/M.2 EdgeTPU, gasket/apex driver)" +
                        ("" if access else ": not accessible for this user"),
                        "" if access else
                        "add the udev rule SUBSYSTEM==\"apex\", MODE=\"0660\", GROUP=\"apex\" and join the apex group")
        if not self._coral_present:
            yield Check(s, "coral", WARN,
                        f"no Coral found (USB {':'.join(CORAL_USB_BOOT)} or {':'.join(CORAL_USB_READY)}, "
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
                        + (" (the Coral then fails with 'Failed to load delegate' unless run as root)"
                           if (boot or ready) else ""),
                        "sudo tee /etc/udev/rules.d/99-edgetpu-accelerator.rules <<'EOF'\n" + UDEV_RULE +
                        "\nEOF\nsudo udevadm control --reload-rules && sudo udevadm trigger, then replug the Coral")
        yield self._group_check(s, "plugdev", "plugdev", "the Coral's udev rules grant access to it",
                                bool(boot or ready))

