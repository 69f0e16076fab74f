"""``edge doctor``'s bus and device sections: I2C buses and an MPU-6050 probe (WHO_AM_I only: nothing is
written), CAN interfaces and their state, the camera stack, and the GPIO pin factory.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
from typing import Any, Iterator

from edge.doctor.base import FAIL, OK, WARN, Check, DoctorBase, _first_version, _try_import, _version

MPU_ADDRESSES = (0x68, 0x69)
WHO_AM_I_REGISTER = 0x75
KNOWN_WHO_AM_I = {0x68: "MPU-6050", 0x70: "MPU-6500", 0x71: "MPU-9250", 0x73: "MPU-9255", 0x98: "ICM-20689",
                  0x12: "ICM-20602", 0x11: "ICM-20600"}
CAN_ARPHRD = "280"


class DeviceChecks(DoctorBase):
    """The ``i2c``, ``can``, ``camera`` and ``gpio`` sections."""

    def check_i2c(self) -> Iterator[Check]:
        s = "i2c"
        buses = self.glob("/dev/i2c-*")
        if not buses:
            enabled = re.search(r"^\s*dtparam=i2c(_arm)?=on", self._boot_config(), re.M)
            yield Check(s, "buses", WARN, "no I2C bus (/dev/i2c-*)"
                        + ("; config.txt enables it: reboot, or load i2c-dev" if enabled else ""),
                        "sudo raspi-config nonint do_i2c 0 (or dtparam=i2c_arm=on in /boot/firmware/config.txt), "
                        "then reboot")
            return
        blocked = [b for b in buses if not os.access(self.path(b), os.R_OK | os.W_OK)]
        yield Check(s, "buses", OK if not blocked else FAIL, ", ".join(buses)
                    + (f"; not accessible: {blocked}" if blocked else ""),
                    "" if not blocked else "sudo usermod -aG i2c $USER, then log out and back in")
        if not self.probe:
            yield Check(s, "mpu-6050", OK, "not probed (--no-probe)")
            return
        numbers = self.i2c_buses if self.i2c_buses is not None else sorted(
            int(b.rsplit("-", 1)[1]) for b in buses if b.rsplit("-", 1)[1].isdigit())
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
            yield Check(s, "mpu-6050", WARN, "; ".join(odd),
                        "edge's MPU6050 driver expects WHO_AM_I 0x68; check the part number")
        else:
            yield Check(s, "mpu-6050", WARN, f"no MPU-6050 answers at 0x68/0x69 on bus(es) {numbers}" +
                        (f" ({'; '.join(errors)})" if errors else ""),
                        "check the wiring: VCC to 3.3 V (pin 1), GND (pin 6), SDA to GPIO2 (pin 3), "
                        "SCL to GPIO3 (pin 5); "
                        "AD0 low gives 0x68; `i2cdetect -y 1` lists what answers")

    # -- CAN --------------------------------------------------------------------------------------

    def check_can(self) -> Iterator[Check]:
        s = "can"
        interfaces = [os.path.basename(p) for p in self.glob("/sys/class/net/*")
                      if self.read(p + "/type") == CAN_ARPHRD]
        pycan = _version("python-can")
        if pycan is None:
            yield Check(s, "python-can", WARN, "python-can is not installed", "pip install 'edge-robotics[drivers]'")
        else:
            yield Check(s, "python-can", OK, f"python-can {pycan}"
                        + (f", cantools {_version('cantools')}" if _version("cantools") else ""))
        if not interfaces:
            yield Check(s, "interfaces", WARN, "no SocketCAN interface",
                        "for an MCP2515 HAT add dtoverlay=mcp2515-can0,oscillator=16000000,interrupt=25 to config.txt "
                        "and reboot; without hardware: sudo modprobe vcan && sudo ip link add dev vcan0 type vcan "
                        "&& sudo ip link set up vcan0")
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
            desc = (f"{name} ({kind}): {operstate}" + (f", {bitrate // 1000} kbit/s" if bitrate else "")
                    + (f", {state}" if state else ""))
            if not up:
                yield Check(s, name, WARN, desc,
                            f"sudo ip link set {name} up type can bitrate 500000" if kind == "can"
                            else f"sudo ip link set up {name}")
            elif state == "BUS-OFF":
                yield Check(s, name, FAIL, desc + ": the controller stopped after too many errors",
                            f"fix the bus (termination, bitrate, wiring), then sudo ip link set {name} type can "
                            "restart-ms 100")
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
        libcamera = (self.glob("/usr/lib/*/libcamera.so*") + self.glob("/usr/lib/libcamera.so*")
                     + self.glob("/usr/local/lib/*/libcamera.so*"))
        if picam is not None:
            err = _try_import("picamera2") if self.live else None
            yield Check(s, "picamera2", FAIL if err else OK, f"picamera2 {picam}"
                        + (f" does not import: {err}" if err else ""),
                        "sudo apt install python3-picamera2 (and create the venv with --system-site-packages)"
                        if err else "")
        else:
            yield Check(s, "picamera2", WARN, "picamera2 is not installed (the Pi camera source)",
                        "on a Pi: sudo apt install python3-picamera2, and create the venv with --system-site-packages")
        if libcamera:
            yield Check(s, "libcamera", OK, libcamera[0])
        else:
            yield Check(s, "libcamera", WARN, "libcamera is not installed (picamera2 needs it)",
                        "sudo apt install libcamera-apps (Raspberry Pi OS)")
        config = self._boot_config()
        if re.search(r"^\s*start_x\s*=\s*1", config, re.M):
            yield Check(s, "camera stack", WARN,
                        "the legacy camera stack is enabled (start_x=1): libcamera/picamera2 cannot use the camera",
                        "remove start_x=1 and set camera_auto_detect=1 in config.txt, then reboot")
        lister = (next((c for c in ("rpicam-hello", "libcamera-hello") if shutil.which(c)), None)
                  if self.live and self.probe else None)
        if lister:
            out = self.command(lister, "--list-cameras") or ""
            cams = re.findall(r"^\s*\d+\s*:\s*(.+)$", out, re.M)
            yield Check(s, "cameras", OK if cams else WARN,
                        "; ".join(cams) if cams else f"{lister} --list-cameras found none",
                        "" if cams else "check the ribbon cable (contacts towards the board's HDMI side on a Pi 4) "
                                        "and camera_auto_detect=1")
        video = self.glob("/dev/video*")
        cv2 = _first_version("opencv-python-headless", "opencv-python", "opencv-contrib-python")
        detail = (f"{len(video)} V4L2 device(s): {', '.join(video[:6])}" if video else "no /dev/video* device") + \
                 (f"; OpenCV {cv2[1]} ({cv2[0]}) can read USB cameras and files" if cv2[0]
                  else "; OpenCV is not installed")
        yield Check(s, "video devices", OK if video or cv2[0] else WARN, detail,
                    "" if video or cv2[0] else "pip install 'edge-robotics[drivers]' for the OpenCV source")

    # -- GPIO -------------------------------------------------------------------------------------

    def check_gpio(self) -> Iterator[Check]:
        s = "gpio"
        from importlib.util import find_spec

        gz = _version("gpiozero")
        if gz is None:
            yield Check(s, "gpiozero", WARN, "gpiozero is not installed (drives the L298N)",
                        "pip install 'edge-robotics[drivers]'")
        else:
            yield Check(s, "gpiozero", OK, f"gpiozero {gz}")

        def importable(module: str) -> bool:
            try:
                return find_spec(module) is not None
            except (ImportError, ValueError):
                return False

        chips = self.glob("/dev/gpiochip*")
        forced = os.environ.get("GPIOZERO_PIN_FACTORY")
        libraries = [(name, module)
                     for name, module in (("lgpio", "lgpio"), ("rpigpio", "RPi.GPIO"), ("pigpio", "pigpio"))
                     if importable(module)]
        if forced:
            yield Check(s, "pin factory", OK if forced != "mock" else WARN,
                        f"GPIOZERO_PIN_FACTORY={forced}"
                        + (": pins are simulated, nothing moves" if forced == "mock" else ""))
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
            yield Check(s, "pin factory", WARN,
                        "none of lgpio, RPi.GPIO, pigpio is installed: gpiozero falls back to its "
                        "native factory (no hardware PWM)", "sudo apt install python3-lgpio (or pip install lgpio)")
        else:
            yield Check(s, "pin factory", WARN,
                        "no GPIO on this machine (no /dev/gpiochip*, no pin library): motor code "
                        "needs gpiozero's mock factory here (GPIOZERO_PIN_FACTORY=mock), as the tests use")
        if chips:
            blocked = [c for c in chips if not os.access(self.path(c), os.R_OK | os.W_OK)]
            yield Check(s, "gpiochips", OK if not blocked else FAIL, ", ".join(chips)
                        + (f"; not accessible: {blocked}" if blocked else ""),
                        "" if not blocked else "sudo usermod -aG gpio $USER, then log out and back in")

