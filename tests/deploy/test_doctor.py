"""`edge doctor`: honest on this machine (no Pi hardware), and right about a Pi's files.

The Pi cases build a directory tree with what a Raspberry Pi's kernel exposes (device-tree model, USB ids
in sysfs, udev rules, /dev nodes, a SocketCAN interface's sysfs entries) and point the doctor's ``root``
at it; the MPU-6050 probe talks to hil_sim's register-level virtual chip through a virtual SMBus."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from edge.doctor import FAIL, OK, SECTIONS, WARN, Doctor, format_report, summary

ROOT = Path(__file__).resolve().parents[2]


def _edge(*args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run([sys.executable, "-m", "edge", "doctor", *args], capture_output=True, text=True, env=env, timeout=120)


def _by_name(checks):
    return {(c.section, c.name): c for c in checks}


def test_doctor_on_this_machine_reports_honestly_and_exits_cleanly():
    out = _edge("--json")
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    checks = report["checks"]
    assert {c["section"] for c in checks} == set(SECTIONS)
    assert all(c["status"] in (OK, WARN, FAIL) and c["detail"] for c in checks)
    assert report["summary"] == {s: sum(c["status"] == s for c in checks) for s in (OK, WARN, FAIL)}
    named = {(c["section"], c["name"]): c for c in checks}
    # What this machine has is named with its version; what it lacks is said, with the fix.
    assert named[("platform", "python")]["detail"].startswith(f"Python {sys.version.split()[0]}")
    if not Path("/proc/device-tree/model").exists():
        assert named[("platform", "device")]["status"] == WARN and "not a Raspberry Pi" in named[("platform", "device")]["detail"]
    if not list(Path("/dev").glob("i2c-*")):
        assert named[("i2c", "buses")]["status"] == WARN and "raspi-config" in named[("i2c", "buses")]["fix"]
    coral_ids = {"1a6e:089a", "18d1:9302"}
    usb = [f"{(d / 'idVendor').read_text().strip()}:{(d / 'idProduct').read_text().strip()}"
           for d in Path("/sys/bus/usb/devices").glob("*") if (d / "idVendor").exists() and (d / "idProduct").exists()]
    if not coral_ids & set(usb) and not list(Path("/dev").glob("apex_*")):
        assert named[("edgetpu", "coral")]["status"] == WARN and "CPU INT8" in named[("edgetpu", "coral")]["detail"]
    text = _edge()
    assert text.returncode == 0 and "ok" in text.stdout and "warnings" in text.stdout.splitlines()[-1]


def test_strict_exits_1_only_when_something_fails(tmp_path):
    # A tree where the Coral is plugged in but has no udev rule: a failure.
    (tmp_path / "sys/bus/usb/devices/1-1").mkdir(parents=True)
    (tmp_path / "sys/bus/usb/devices/1-1/idVendor").write_text("1a6e\n")
    (tmp_path / "sys/bus/usb/devices/1-1/idProduct").write_text("089a\n")
    out = _edge("--strict", "--root", str(tmp_path), "--section", "edgetpu", "--json")
    assert out.returncode == 1 and json.loads(out.stdout)["summary"][FAIL] >= 1
    assert _edge("--strict", "--root", str(tmp_path), "--section", "platform").returncode == 0


def _write(root: Path, rel: str, text: str | bytes) -> None:
    p = root / rel.lstrip("/")
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_bytes(text if isinstance(text, bytes) else text.encode())


@pytest.fixture
def pi_tree(tmp_path) -> Path:
    """What a Pi 4 with a Coral (firmware loaded), I2C on, an MCP2515 CAN HAT and its group file shows."""
    r = tmp_path / "pi"
    _write(r, "/proc/device-tree/model", b"Raspberry Pi 4 Model B Rev 1.4\x00")
    _write(r, "/proc/cpuinfo", "processor\t: 0\nmodel name\t: ARMv8 Processor rev 3 (v8l)\nprocessor\t: 1\nprocessor\t: 2\n"
                               "processor\t: 3\nHardware\t: BCM2835\nModel\t\t: Raspberry Pi 4 Model B Rev 1.4\n")
    _write(r, "/sys/devices/system/cpu/cpu0/cpufreq/scaling_governor", "ondemand\n")
    _write(r, "/sys/class/thermal/thermal_zone0/temp", "51234\n")
    _write(r, "/etc/os-release", 'PRETTY_NAME="Debian GNU/Linux 12 (bookworm)"\n')
    _write(r, "/proc/sys/kernel/version", "#1 SMP PREEMPT Debian 1:6.6.51-1+rpt3 (2024-10-08)\n")
    _write(r, "/sys/bus/usb/devices/2-1/idVendor", "18d1\n")
    _write(r, "/sys/bus/usb/devices/2-1/idProduct", "9302\n")
    _write(r, "/sys/bus/usb/devices/2-1/speed", "5000\n")
    _write(r, "/sys/bus/usb/devices/usb1/idVendor", "1d6b\n")
    _write(r, "/sys/bus/usb/devices/usb1/idProduct", "0002\n")
    _write(r, "/usr/lib/aarch64-linux-gnu/libedgetpu.so.1.0", b"\x7fELF")
    _write(r, "/var/lib/dpkg/status", "Package: libedgetpu1-std\nStatus: install ok installed\nVersion: 16.0\n\n"
                                      "Package: other\nStatus: install ok installed\nVersion: 1\n")
    _write(r, "/usr/lib/udev/rules.d/60-libedgetpu1-std.rules",
           'SUBSYSTEM=="usb",ATTRS{idVendor}=="1a6e",GROUP="plugdev"\nSUBSYSTEM=="usb",ATTRS{idVendor}=="18d1",GROUP="plugdev"\n')
    _write(r, "/etc/group", "root:x:0:\nplugdev:x:46:pi\ni2c:x:998:pi\n")
    _write(r, "/dev/i2c-1", b"")
    _write(r, "/dev/gpiochip0", b"")
    _write(r, "/boot/firmware/config.txt", "dtparam=i2c_arm=on\ndtoverlay=mcp2515-can0,oscillator=16000000,interrupt=25\n")
    _write(r, "/sys/class/net/can0/type", "280\n")
    _write(r, "/sys/class/net/can0/operstate", "up\n")
    _write(r, "/sys/class/net/can0/flags", "0x40c1\n")
    (r / "sys/class/net/can0/device").mkdir()
    _write(r, "/sys/class/net/eth0/type", "1\n")
    _write(r, "/usr/lib/aarch64-linux-gnu/libcamera.so.0.3", b"\x7fELF")
    _write(r, "/dev/video0", b"")
    return r


def _virtual_mpu_bus(addresses=(0x68,), who=None):
    from hil_sim.clock import SimClock
    from hil_sim.devices.i2c import VirtualMPU6050, VirtualSMBus

    clock = SimClock()
    devices = {a: VirtualMPU6050(lambda t: (np.array([0.0, 0.0, 9.81]), np.zeros(3)), clock, noise=0.0) for a in addresses}
    if who is not None:
        for chip in devices.values():
            chip.regs[0x75] = who  # a look-alike part (MPU-6500...) answers another WHO_AM_I
    return lambda n: VirtualSMBus(devices, bus_number=n)


def test_a_pi_with_coral_i2c_imu_and_can(pi_tree):
    checks = Doctor(pi_tree, open_i2c=_virtual_mpu_bus()).run()
    got = _by_name(checks)
    assert got[("platform", "device")].status == OK and got[("platform", "device")].detail == "Raspberry Pi 4 Model B Rev 1.4"
    assert "4 cores" in got[("platform", "cpu")].detail and "ARMv8" in got[("platform", "cpu")].detail
    assert got[("platform", "cpu governor")].status == WARN and "performance" in got[("platform", "cpu governor")].fix
    assert got[("platform", "temperature")].status == OK and "51.2 °C" in got[("platform", "temperature")].detail
    assert got[("edgetpu", "libedgetpu")].status == OK and "libedgetpu1-std 16.0" in got[("edgetpu", "libedgetpu")].detail
    assert got[("edgetpu", "coral usb")].status == OK and "18d1:9302: firmware loaded" in got[("edgetpu", "coral usb")].detail
    assert got[("edgetpu", "udev rules")].status == OK
    assert ("edgetpu", "coral usb speed") not in got  # on a USB 3 port
    assert got[("i2c", "buses")].status == OK and "/dev/i2c-1" in got[("i2c", "buses")].detail
    assert got[("i2c", "mpu-6050")].status == OK and "MPU-6050 at 0x68 on /dev/i2c-1" in got[("i2c", "mpu-6050")].detail
    assert got[("can", "can0")].status == OK and got[("can", "can0")].detail.startswith("can0 (can): up")
    assert ("can", "eth0") not in got
    assert got[("gpio", "gpiochips")].status == OK
    assert got[("camera", "libcamera")].status == OK
    assert got[("realtime", "kernel")].status == WARN and "not PREEMPT_RT" in got[("realtime", "kernel")].detail
    report = format_report(checks)
    assert "Raspberry Pi 4 Model B Rev 1.4" in report and "fix: echo performance" in report


def test_coral_before_firmware_load_on_usb2_without_udev_rules(pi_tree):
    for f in ("idVendor", "idProduct", "speed"):
        (pi_tree / "sys/bus/usb/devices/2-1" / f).write_text({"idVendor": "1a6e", "idProduct": "089a", "speed": "480"}[f])
    (pi_tree / "usr/lib/udev/rules.d/60-libedgetpu1-std.rules").unlink()
    got = _by_name(Doctor(pi_tree, probe=False).run(["edgetpu"]))
    assert "1a6e:089a: firmware not loaded yet" in got[("edgetpu", "coral usb")].detail
    assert got[("edgetpu", "coral usb speed")].status == WARN and "USB 3" in got[("edgetpu", "coral usb speed")].fix
    rules = got[("edgetpu", "udev rules")]
    assert rules.status == FAIL and 'ATTRS{idVendor}=="1a6e",GROUP="plugdev"' in rules.fix and "udevadm" in rules.fix


def test_a_coral_without_libedgetpu_fails_with_the_install_command(pi_tree):
    (pi_tree / "usr/lib/aarch64-linux-gnu/libedgetpu.so.1.0").unlink()
    got = _by_name(Doctor(pi_tree, probe=False).run(["edgetpu"]))
    assert got[("edgetpu", "libedgetpu")].status == FAIL and "apt install libedgetpu1-std" in got[("edgetpu", "libedgetpu")].fix


def test_mpu_probe_finds_nothing_or_a_look_alike(pi_tree):
    got = _by_name(Doctor(pi_tree, open_i2c=_virtual_mpu_bus(addresses=())).run(["i2c"]))
    assert got[("i2c", "mpu-6050")].status == WARN and "SDA to GPIO2 (pin 3)" in got[("i2c", "mpu-6050")].fix
    got = _by_name(Doctor(pi_tree, open_i2c=_virtual_mpu_bus(addresses=(0x69,), who=0x70)).run(["i2c"]))
    assert got[("i2c", "mpu-6050")].status == WARN and "WHO_AM_I 0x70: MPU-6500" in got[("i2c", "mpu-6050")].detail
    got = _by_name(Doctor(pi_tree, probe=False).run(["i2c"]))
    assert got[("i2c", "mpu-6050")].detail == "not probed (--no-probe)"


def test_can_interface_down_and_absent(pi_tree):
    (pi_tree / "sys/class/net/can0/operstate").write_text("down\n")
    (pi_tree / "sys/class/net/can0/flags").write_text("0x1080\n")
    got = _by_name(Doctor(pi_tree).run(["can"]))
    assert got[("can", "can0")].status == WARN and "bitrate 500000" in got[("can", "can0")].fix
    import shutil

    shutil.rmtree(pi_tree / "sys/class/net/can0")
    got = _by_name(Doctor(pi_tree).run(["can"]))
    assert got[("can", "interfaces")].status == WARN and "mcp2515" in got[("can", "interfaces")].fix


def test_legacy_camera_stack_and_hot_soc(pi_tree):
    (pi_tree / "boot/firmware/config.txt").write_text("start_x=1\n")
    (pi_tree / "sys/class/thermal/thermal_zone0/temp").write_text("83100\n")
    got = _by_name(Doctor(pi_tree, probe=False).run(["camera", "platform"]))
    assert got[("camera", "camera stack")].status == WARN and "camera_auto_detect=1" in got[("camera", "camera stack")].fix
    assert got[("platform", "temperature")].status == FAIL


def test_an_empty_root_never_crashes(tmp_path):
    checks = Doctor(tmp_path).run()
    assert {c.section for c in checks} == set(SECTIONS)
    assert not [c for c in checks if c.name == "checks"], [c for c in checks if c.name == "checks"]
    n = summary(checks)
    assert n[OK] + n[WARN] + n[FAIL] == len(checks)


def test_a_check_that_breaks_is_reported_not_raised(tmp_path, monkeypatch):
    def broken(self):
        raise RuntimeError("sysfs went away")
        yield  # pragma: no cover

    monkeypatch.setattr(Doctor, "check_can", broken)
    checks = Doctor(tmp_path).run(["can", "gpio"])
    bad = [c for c in checks if c.section == "can"]
    assert len(bad) == 1 and bad[0].status == WARN and "RuntimeError: sysfs went away" in bad[0].detail
    assert any(c.section == "gpio" for c in checks)


def test_sched_fifo_is_tried_on_a_throwaway_thread_only():
    before = os.sched_getscheduler(0)
    allowed, why = Doctor.try_sched_fifo()
    assert isinstance(allowed, bool) and why
    assert os.sched_getscheduler(0) == before  # the calling thread is untouched


def test_plugdev_membership_from_the_group_file(pi_tree, monkeypatch):
    monkeypatch.setattr(Doctor, "_user", lambda self: ("pi", 1000, 1000))
    got = _by_name(Doctor(pi_tree, probe=False).run(["edgetpu"]))
    assert got[("edgetpu", "plugdev")].status == OK and "pi is in the plugdev group" in got[("edgetpu", "plugdev")].detail
    monkeypatch.setattr(Doctor, "_user", lambda self: ("bob", 1001, 1001))
    got = _by_name(Doctor(pi_tree, probe=False).run(["edgetpu"]))
    assert got[("edgetpu", "plugdev")].status == FAIL and "usermod -aG plugdev bob" in got[("edgetpu", "plugdev")].fix


@pytest.mark.parametrize("legacy, numpy, status", [
    ("2.9.0", "2.1.3", FAIL),      # as strings "2.9.0" < "2.15" is False: this once passed as fine
    ("2.5.0.post1", "2.0.0", FAIL),
    ("2.14.0", "2.0.0rc1", FAIL),
    ("2.15.0", "2.1.3", OK),       # (no such release yet; a numpy-2 build would be)
    ("2.9.0", "1.26.4", OK),
])
def test_tflite_runtime_before_2_15_needs_numpy_1_by_number_not_by_string(tmp_path, monkeypatch, legacy, numpy, status):
    import edge.doctor.backends as backends

    versions = {"tflite-runtime": legacy, "numpy": numpy}
    monkeypatch.setattr(backends, "_version", versions.get)
    monkeypatch.setattr(backends, "_try_import", lambda module: None)
    got = _by_name(Doctor(tmp_path, probe=False).run(["backends"]))[("backends", "tflite-runtime")]
    assert got.status == status, got
    assert ("built against numpy 1.x" in got.detail) == (status == FAIL)


def test_release_numbers_are_read_as_numbers():
    from edge.doctor.base import _release

    assert _release("2.9.0") < _release("2.15") and _release("2.14.0rc1") == (2, 14, 0)
    assert _release("1.26.4") < (2,) <= _release("2.0.0") and _release("garbage") == () and _release(None) == ()
