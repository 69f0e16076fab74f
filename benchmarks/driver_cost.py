"""Per-sample driver cost against a 100 Hz control budget, each next to the obvious alternative.

    python benchmarks/driver_cost.py            # table on stdout
    python benchmarks/driver_cost.py --json out.json

Rows (median over batches, µs per sample, and the share of a 10 ms cycle):

- MPU-6050: ``MPU6050.read()`` (one 14-byte burst + decode) on a replay bus that answers instantly,
  so the row is the driver's own CPU cost; next to it the per-register way of the common Raspberry Pi
  Python drivers (16 single-byte transfers and Python arithmetic per sample); and a read through the
  HIL's virtual chip (what a simulated run pays). The I2C wire time is computed, not measured:
  9 bits per byte at 400 kHz, start/stop ignored.
- CAN: ``CanSource.handle`` of one tracked frame (decode, range check, table update), next to a bare
  ``cantools`` ``decode_message``; and an untracked id (the cheap drop).
- Camera: ``Preprocessor`` (crop, resize, normalise into a preallocated buffer) of a 640×480 RGB frame
  to 96×96 and 128 → 64, next to the allocating one-liner; and the virtual camera's render of a
  128 px frame.

Ratios are measured side by side in one run; absolute figures depend on the machine (shared here).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import can  # noqa: E402
import cv2  # noqa: E402

from edge.drivers.camera import Preprocessor  # noqa: E402
from edge.drivers.can_source import CanSource  # noqa: E402
from edge.drivers.mpu6050 import MPU6050  # noqa: E402
from hil_sim.clock import SimClock  # noqa: E402
from hil_sim.devices.camera import render  # noqa: E402
from hil_sim.devices.can_node import load_vehicle_db, vehicle_mapping  # noqa: E402
from hil_sim.devices.i2c import VirtualMPU6050, VirtualSMBus  # noqa: E402

BUDGET_US = 10_000.0  # 100 Hz


class ReplayBus:
    """Answers register reads from a fixed register file with no work: isolates driver cost."""

    def __init__(self, regs: bytearray):
        self.regs = regs

    def read_byte_data(self, addr, reg, force=None):
        return self.regs[reg]

    def write_byte_data(self, addr, reg, value, force=None):
        if reg == 0x6B and value & 0x80:
            return
        self.regs[reg] = value

    def read_i2c_block_data(self, addr, reg, length, force=None):
        return list(self.regs[reg : reg + length])


def per_call_us(fn, n: int, batches: int = 7) -> float:
    fn()  # warm up
    samples = []
    for _ in range(batches):
        t0 = time.perf_counter_ns()
        for _ in range(n):
            fn()
        samples.append((time.perf_counter_ns() - t0) / n / 1000.0)
    return statistics.median(samples)


def mpu_rows(n: int) -> list[dict]:
    clock = SimClock()
    chip = VirtualMPU6050(lambda t: (np.array([0.1, 0.2, 9.8]), np.array([0.01, 0.02, 0.03])), clock, seed=1)
    vbus = VirtualSMBus({0x68: chip})
    imu_sim = MPU6050(vbus, clock=clock, stuck_after=0)
    clock.sleep(0.01)
    replay = ReplayBus(bytearray(chip.regs))
    imu = MPU6050(replay, clock=clock, stuck_after=0)

    def per_register():  # the m-rtijn/mpu6050 way: word by word, scale from a config read each time
        def word(r):
            v = (replay.read_byte_data(0x68, r) << 8) + replay.read_byte_data(0x68, r + 1)
            return v - 65536 if v >= 0x8000 else v

        a_scale = {0x00: 16384.0, 0x08: 8192.0, 0x10: 4096.0, 0x18: 2048.0}[replay.read_byte_data(0x68, 0x1C)]
        g_scale = {0x00: 131.0, 0x08: 65.5, 0x10: 32.8, 0x18: 16.4}[replay.read_byte_data(0x68, 0x1B)]
        accel = [word(r) / a_scale * 9.80665 for r in (0x3B, 0x3D, 0x3F)]
        gyro = [math.radians(word(r) / g_scale) for r in (0x43, 0x45, 0x47)]
        return accel, gyro, word(0x41) / 340.0 + 36.53

    def sim_read():
        clock.sleep(0.001)  # a new sample every call: the chip computes it
        imu_sim.read()

    wire_burst_us = (3 + 14) * 9 / 400e3 * 1e6  # addr+W, reg, addr+R, 14 data bytes
    wire_regs_us = 16 * 4 * 9 / 400e3 * 1e6  # 16 transfers of addr, reg, addr, data
    return [
        {"row": "MPU-6050 read+decode, driver (14-byte burst)", "us": per_call_us(imu.read, n), "wire_us": wire_burst_us},
        {"row": "MPU-6050 per-register reads (common Pi driver style)", "us": per_call_us(per_register, n), "wire_us": wire_regs_us},
        {"row": "MPU-6050 read through the virtual chip (HIL)", "us": per_call_us(sim_read, n)},
    ]


def can_rows(n: int) -> list[dict]:
    db = load_vehicle_db()
    bus = can.Bus(interface="virtual", channel="bench")
    src = CanSource(bus, db, vehicle_mapping("van"), clock=SimClock())
    message = db.get_message_by_name("VAN_IMU")
    data = message.encode({"AccelX": 1.0, "AccelY": -2.0, "RollRate": 0.1, "YawRate": 0.2})
    tracked = can.Message(arbitration_id=message.frame_id, data=data, is_extended_id=False)
    unknown = can.Message(arbitration_id=0x7AB, data=data, is_extended_id=False)
    rows = [
        {"row": "CAN frame into CanSource table (4 signals)", "us": per_call_us(lambda: src.handle(tracked), n)},
        {"row": "CAN bare cantools decode_message", "us": per_call_us(lambda: db.decode_message(message.frame_id, data), n)},
        {"row": "CAN unknown id dropped by CanSource", "us": per_call_us(lambda: src.handle(unknown), n)},
    ]
    bus.shutdown()
    return rows


def camera_rows(n: int) -> list[dict]:
    rng = np.random.default_rng(0)
    vga = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    small = render(0.1, 128, scene_seed=1)
    pre96 = Preprocessor((96, 96), crop="center")
    pre64 = Preprocessor((64, 64))

    def naive96():
        h, w = vga.shape[:2]
        s = min(h, w)
        crop = vga[(h - s) // 2 : (h - s) // 2 + s, (w - s) // 2 : (w - s) // 2 + s]
        return (cv2.resize(crop, (96, 96), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0)[None]

    def naive64():
        return (cv2.resize(small, (64, 64), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0)[None]

    angles = iter(np.linspace(-0.5, 0.5, 10_000_000))
    return [
        {"row": "camera preprocess 640x480 -> 96x96, preallocated", "us": per_call_us(lambda: pre96(vga), n)},
        {"row": "camera preprocess 640x480 -> 96x96, allocating one-liner", "us": per_call_us(naive96, n)},
        {"row": "camera preprocess 128 -> 64, preallocated", "us": per_call_us(lambda: pre64(small), n)},
        {"row": "camera preprocess 128 -> 64, allocating one-liner", "us": per_call_us(naive64, n)},
        {"row": "virtual camera render 128 px (HIL)", "us": per_call_us(lambda: render(next(angles), 128, scene_seed=1), max(50, n // 4))},
    ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--n", type=int, default=2000, help="calls per batch (default 2000)")
    parser.add_argument("--json", help="also write the rows to this JSON file")
    args = parser.parse_args(argv)
    cv2.setNumThreads(1)  # the Pi runs the control loop on one core
    rows = mpu_rows(args.n) + can_rows(args.n) + camera_rows(max(200, args.n // 4))
    print(f"{'row':62s} {'µs/sample':>10s} {'% of 10 ms':>10s} {'wire µs':>8s}")
    for r in rows:
        wire = f"{r['wire_us']:8.0f}" if "wire_us" in r else f"{'':8s}"
        print(f"{r['row']:62s} {r['us']:10.1f} {100 * r['us'] / BUDGET_US:9.2f}% {wire}")
    def ratio(a, b):
        return rows[b]["us"] / rows[a]["us"]
    print(f"\nper-register / burst (CPU): {ratio(0, 1):.1f}x;  CanSource / bare cantools: {rows[3]['us'] / rows[4]['us']:.2f}x;  "
          f"allocating / preallocated 96 px: {ratio(6, 7):.2f}x, 64 px: {ratio(8, 9):.2f}x")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump({"budget_us": BUDGET_US, "rows": rows}, fh, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
