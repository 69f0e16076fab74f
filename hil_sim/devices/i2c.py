"""A virtual I2C bus with the ``smbus2.SMBus`` methods drivers use, and a register-level MPU-6050.

:class:`VirtualSMBus` routes each transfer to the device at its address (a missing address NACKs with
``OSError(EREMOTEIO)``, as ``smbus2`` on ``/dev/i2c-1`` does). :class:`VirtualMPU6050` answers the
chip's register protocol from a plant's true specific force and angular rate, with its own register
map (:mod:`hil_sim.devices.mpu6050_regmap`, not the driver's):

- WHO_AM_I 0x68; PWR_MGMT_1 reset value 0x40 (asleep): while SLEEP is set the data registers hold
  their last values; DEVICE_RESET restores every register's reset value; SIGNAL_PATH_RESET leaves the
  data registers as they are (the register map says so), USER_CTRL.SIG_COND_RESET clears them.
- INT_STATUS: every bit (DATA_RDY, FIFO_OFLOW) clears when the register is read.
- A transfer touching an address above 0x7F (no register there) is not acknowledged: ``OSError``
  EREMOTEIO, as for a missing device (:func:`i2c_nack`), with no effect on the chip.
- Full-scale bits of GYRO_CONFIG/ACCEL_CONFIG give the datasheet sensitivities; values clip at int16.
- Data registers update at the sample rate (gyro output rate / (1 + SMPLRT_DIV)); a read returns the
  latest sample, so reading faster than the rate repeats it, as the chip does.
- The DLPF (CONFIG.DLPF_CFG) is modelled as the datasheet table's delay (truth evaluated at
  ``t - delay``) and sets the noise bandwidth (noise std = density × √bandwidth).
- Burst reads auto-increment and come from one sample (the chip's shadow registers); reads of
  FIFO_R_W do not increment and pop FIFO bytes; the FIFO holds 1024 bytes, overwrites its oldest data
  when full and sets INT_STATUS.FIFO_OFLOW.

Not modelled: the DMP, self-test, motion interrupts, the auxiliary I2C master, cycle mode, clock
source differences, and the DLPF's amplitude response (only its delay).

Example::

    clock = SimClock()
    chip = VirtualMPU6050(lambda t: (np.array([0, 0, 9.81]), np.zeros(3)), clock)
    bus = VirtualSMBus({0x68: chip})
    imu = MPU6050(bus, clock=clock)
"""

from __future__ import annotations

import bisect
import errno
import math
import os
from typing import Any, Callable, Mapping

import numpy as np

from edge.drivers.orientation import orientation_matrix
from edge.lifecycle import Closing
from hil_sim.devices import mpu6050_regmap as reg
from hil_sim.faults import FaultSchedule

Truth = Callable[[float], "tuple[np.ndarray, np.ndarray]"]

#: datasheet noise densities: accel 400 µg/√Hz, gyro 0.005 °/s/√Hz
ACCEL_NOISE_DENSITY_MPS2 = 400e-6 * reg.STANDARD_GRAVITY_MPS2
GYRO_NOISE_DENSITY_RADS = math.radians(0.005)


def i2c_nack() -> OSError:
    """The error ``smbus2`` raises when a transfer is not acknowledged: the Pi's I2C controller
    (i2c-bcm2835) reports a NACK in any phase (address, register or data byte) as EREMOTEIO."""
    return OSError(errno.EREMOTEIO, os.strerror(errno.EREMOTEIO))


STANDARD_GRAVITY_WORLD_MPS2 = np.array([0.0, 0.0, -reg.STANDARD_GRAVITY_MPS2])  # z up


def specific_force(accel_world_mps2: Any, body_from_world: Any) -> np.ndarray:
    """What an accelerometer measures: acceleration minus gravity, in the body frame.

    ``accel_world_mps2`` (3,) in a z-up world frame, ``body_from_world`` the 3×3 rotation taking world
    vectors into the body frame. At rest and level this gives (0, 0, +9.81).
    """
    return np.asarray(body_from_world, dtype=float) @ (np.asarray(accel_world_mps2, dtype=float) - STANDARD_GRAVITY_WORLD_MPS2)


class VirtualMPU6050:
    """Register-level MPU-6050 fed by ``truth(t_s) -> (specific_force_mps2 (3,), angular_rate_rads (3,))``
    in the chip's frame (or in a body frame with ``mounting``: chip = mountingᵀ @ body, the inverse of
    the driver's ``orientation``).

    On a clock with tickers (SimClock) the truth is recorded every ``record_period_s`` (the plant's
    present state, as a stateful plant can only answer for now) and samples are interpolated from
    that history; ``record_period_s=None`` calls ``truth(t)`` directly at each sample's (delayed)
    time, for analytic truths.

    Errors of a real part, all optional: ``accel_bias_mps2``, ``gyro_bias_rads`` (3,), ``scale_error``
    (fractional, scalar or (6,) for ax..gz), ``noise`` (multiplier on the datasheet densities; 0 for
    exact values: then a constant truth gives bit-identical bursts, which the driver's stuck
    detection flags after ``stuck_after`` reads, as it would on a real part; pass ``stuck_after=0``).
    ``temperature_c`` is a constant or a callable of time. ``faults`` with ``name`` as target inject
    the I2C faults of :mod:`hil_sim.faults`.
    """

    def __init__(
        self,
        truth: Truth,
        clock: Any,
        *,
        mounting: Any = None,
        noise: float = 1.0,
        accel_bias_mps2: Any = (0.0, 0.0, 0.0),
        gyro_bias_rads: Any = (0.0, 0.0, 0.0),
        scale_error: Any = 0.0,
        temperature_c: float | Callable[[float], float] = 25.0,
        seed: int = 0,
        faults: FaultSchedule | None = None,
        name: str = "imu",
        record_period_s: float | None = 0.001,
    ):
        self.truth = truth
        self.clock = clock
        self.mounting = orientation_matrix(mounting)
        self.noise = float(noise)
        self.accel_bias_mps2 = np.asarray(accel_bias_mps2, dtype=float)
        self.gyro_bias_rads = np.asarray(gyro_bias_rads, dtype=float)
        self.scale = 1.0 + np.broadcast_to(np.asarray(scale_error, dtype=float), (6,))
        self.temperature_c = temperature_c
        self.rng = np.random.default_rng(seed)
        self.faults = faults if faults is not None else FaultSchedule()
        self.name = name
        self.regs = bytearray(reg.REGISTER_COUNT)
        self.fifo = bytearray()
        self.samples_taken = 0
        self._events_until_s = clock.now()  # event faults (brown_out) up to here have been applied
        self._reset_registers()
        # A stateful plant answers only for "now": on a clock with tickers the chip records the truth
        # every record_period_s and samples that history (linear interpolation) at t - DLPF delay.
        # Without tickers, or with record_period_s=None, truth(t) is asked directly (analytic truths).
        self._hist_t: list[float] = []
        self._hist_v: list[np.ndarray] = []
        self._ticker = None
        if record_period_s is not None and hasattr(clock, "add_ticker"):
            self._hist_keep = max(8, int(math.ceil(0.25 / record_period_s)) + 2)
            self._record(clock.now())
            self._ticker = clock.add_ticker(record_period_s, self._record)

    def _record(self, t_s: float) -> None:
        force, rate = self.truth(t_s)
        self._hist_t.append(float(t_s))
        self._hist_v.append(np.concatenate([np.asarray(force, dtype=float), np.asarray(rate, dtype=float)]))
        if len(self._hist_t) > 2 * self._hist_keep:  # amortised trim
            del self._hist_t[: self._hist_keep]
            del self._hist_v[: self._hist_keep]

    def _truth_at(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        if self._ticker is None:
            force, rate = self.truth(t_s)
            return np.asarray(force, dtype=float), np.asarray(rate, dtype=float)
        times = self._hist_t
        i = bisect.bisect_right(times, t_s)
        if i == 0:
            v = self._hist_v[0]
        elif i == len(times):
            v = self._hist_v[-1]  # between records: hold the newest
        else:
            t0, t1 = times[i - 1], times[i]
            w = (t_s - t0) / (t1 - t0) if t1 > t0 else 1.0
            v = self._hist_v[i - 1] * (1.0 - w) + self._hist_v[i] * w
        return v[0:3], v[3:6]

    def detach(self) -> None:
        """Stop recording the truth (removes the clock ticker). Safe to call twice."""
        if self._ticker is not None:
            self.clock.remove_ticker(self._ticker)
            self._ticker = None

    # ---- the wire --------------------------------------------------------------------------
    @staticmethod
    def _check_registers(address: int, last: int) -> None:
        """NACK a transfer that touches a register the chip does not have (above 0x7F), before any effect."""
        if not 0 <= address <= last < reg.REGISTER_COUNT:
            raise i2c_nack()

    def _clear_int_status(self) -> None:
        self.regs[reg.INT_STATUS] &= ~reg.INT_STATUS_CLEARED_BY_READ & 0xFF

    def read_register(self, address: int) -> int:
        self._check_registers(address, address)
        self._update()
        if address == reg.FIFO_R_W:
            return self._pop_fifo()
        value = self.regs[address]
        if address == reg.INT_STATUS:
            self._clear_int_status()
        return value

    def read_block(self, address: int, length: int) -> list[int]:
        if address == reg.FIFO_R_W:  # FIFO reads do not auto-increment
            self._check_registers(address, address)
            self._update()
            return [self._pop_fifo() for _ in range(length)]
        self._check_registers(address, address + max(length, 1) - 1)
        self._update()
        out = list(self.regs[address : address + length])  # one snapshot: no _update() between bytes of a burst
        if address <= reg.INT_STATUS < address + length:
            self._clear_int_status()
        return out

    def write_register(self, address: int, value: int) -> None:
        self._check_registers(address, address)
        self._update()
        value &= 0xFF
        if address == reg.PWR_MGMT_1 and value & reg.PWR_MGMT_1_DEVICE_RESET:
            self._reset_registers()
            return
        if address == reg.USER_CTRL:
            if value & reg.USER_CTRL_FIFO_RESET:
                self.fifo.clear()
            if value & reg.USER_CTRL_SIG_COND_RESET:  # Register 106: this one does clear the sensor registers
                self.regs[reg.ACCEL_XOUT_H : reg.ACCEL_XOUT_H + reg.DATA_BYTES] = bytes(reg.DATA_BYTES)
            value &= ~(reg.USER_CTRL_FIFO_RESET | reg.USER_CTRL_SIG_COND_RESET) & 0xFF  # both self-clearing
        if address == reg.SIGNAL_PATH_RESET:
            # Register 104: "This register is used to reset the analog and digital signal paths of the
            # gyroscope, accelerometer, and temperature sensors. [...] Note: This register does not clear
            # the sensor registers." The model's signal path has no state to reset (its DLPF is a pure
            # delay), so the data registers keep their values; the register is write-only (reads 0).
            return
        if address == reg.FIFO_R_W:
            return
        if address in reg.READ_ONLY:
            return
        was_asleep = self.asleep
        self.regs[address] = value
        if was_asleep and not self.asleep:
            self._last_sample_s = self.clock.now()  # sampling starts at wake-up

    def write_block(self, address: int, values: list[int]) -> None:
        self._check_registers(address, address + max(len(values), 1) - 1)  # refused whole, as a NACK stops the write
        for i, v in enumerate(values):
            self.write_register(address + i, v)

    def check_transfer(self) -> None:
        """Raise the OSError a faulty chip or wire would give for this transfer, if any."""
        t_s = self.clock.now()
        if self.faults.is_active("sensor_off", t_s, self.name):
            raise i2c_nack()
        if self.faults.chance("i2c_error_rate", t_s, self.name):
            raise OSError(errno.EIO, os.strerror(errno.EIO))

    # ---- state -----------------------------------------------------------------------------
    @property
    def asleep(self) -> bool:
        return bool(self.regs[reg.PWR_MGMT_1] & reg.PWR_MGMT_1_SLEEP)

    @property
    def sample_rate_hz(self) -> float:
        dlpf = self.regs[reg.CONFIG] & reg.DLPF_CFG_MASK
        return reg.gyro_output_rate_hz(dlpf) / (1 + self.regs[reg.SMPLRT_DIV])

    def _reset_registers(self) -> None:
        self.regs[:] = bytes(reg.REGISTER_COUNT)
        for address, value in reg.RESET_VALUES.items():
            self.regs[address] = value
        self.fifo.clear()
        self._last_sample_s = 0.0

    def _update(self) -> None:
        """Bring the data registers (and the FIFO) up to the current time."""
        t_now = self.clock.now()
        if self.faults.onsets_between("brown_out", self._events_until_s, t_now, self.name):
            self._reset_registers()  # the supply dipped: power-on state, and no transfer notices
        self._events_until_s = max(self._events_until_s, t_now)
        if self.asleep:
            return
        rate = self.sample_rate_hz
        # Samples fall on the grid k / rate; those after the last one taken and not after now are due.
        first = math.floor(self._last_sample_s * rate + 1e-6) + 1
        last = math.floor(t_now * rate + 1e-6)
        if last < first:
            return
        packet_bytes = reg.fifo_packet_bytes(self.regs[reg.FIFO_EN])
        fifo_on = bool(self.regs[reg.USER_CTRL] & reg.USER_CTRL_FIFO_EN) and packet_bytes > 0
        # Only samples that can still matter are computed: the newest one, or a FIFO's worth.
        keep = reg.FIFO_CAPACITY_BYTES // packet_bytes + 1 if fifo_on else 1
        if last - first + 1 > keep:
            if fifo_on:  # the samples skipped over would have overflowed the FIFO
                self.regs[reg.INT_STATUS] |= reg.INT_STATUS_FIFO_OFLOW
            first = last - keep + 1
        stuck = self.faults.is_active("stuck", t_now, self.name)
        for k in range(first, last + 1):
            counts = self._sample_counts(k / rate)
            if not stuck:
                self.regs[reg.ACCEL_XOUT_H : reg.ACCEL_XOUT_H + reg.DATA_BYTES] = counts
            if fifo_on:
                self._push_fifo(counts)
            self.regs[reg.INT_STATUS] |= reg.INT_STATUS_DATA_RDY
            self.samples_taken += 1
        self._last_sample_s = last / rate

    def _sample_counts(self, t_s: float) -> bytes:
        dlpf = self.regs[reg.CONFIG] & reg.DLPF_CFG_MASK
        a_bw, a_delay, g_bw, g_delay = reg.DLPF.get(dlpf, reg.DLPF[0])
        force_body, rate_body = self._truth_at(t_s - a_delay)
        if g_delay != a_delay:
            _, rate_body = self._truth_at(t_s - g_delay)
        force = self.mounting.T @ np.asarray(force_body, dtype=float) + self.accel_bias_mps2
        rate = self.mounting.T @ np.asarray(rate_body, dtype=float) + self.gyro_bias_rads
        noise_gain = self.noise * self.faults.magnitude("noise_burst", t_s, self.name, default=1.0)
        if noise_gain:
            force = force + self.rng.normal(0.0, ACCEL_NOISE_DENSITY_MPS2 * math.sqrt(a_bw) * noise_gain, 3)
            rate = rate + self.rng.normal(0.0, GYRO_NOISE_DENSITY_RADS * math.sqrt(g_bw) * noise_gain, 3)
        for fault in self.faults.active("bias_drift", t_s, self.name):
            rate = rate + fault.magnitude * (t_s - fault.onset_s)
        afs = (self.regs[reg.ACCEL_CONFIG] >> reg.FS_SEL_SHIFT) & reg.FS_SEL_MASK
        fs = (self.regs[reg.GYRO_CONFIG] >> reg.FS_SEL_SHIFT) & reg.FS_SEL_MASK
        accel_lsb_per_mps2 = reg.ACCEL_LSB_PER_G[afs] / reg.STANDARD_GRAVITY_MPS2
        gyro_lsb_per_rads = reg.GYRO_LSB_PER_DPS[fs] * 180.0 / math.pi
        temp = self.temperature_c(t_s) if callable(self.temperature_c) else self.temperature_c
        values = np.concatenate([
            force * accel_lsb_per_mps2 * self.scale[:3],
            [(temp - reg.TEMP_OFFSET_C) * reg.TEMP_LSB_PER_C],
            rate * gyro_lsb_per_rads * self.scale[3:],
        ])
        counts = np.clip(np.round(values), -32768, 32767).astype(">i2")
        return counts.tobytes()

    def _push_fifo(self, counts: bytes) -> None:
        en = self.regs[reg.FIFO_EN]
        self.fifo += b"".join(counts[start:end] for bit, start, end in reg.FIFO_SOURCES if en & bit)
        overflow = len(self.fifo) - reg.FIFO_CAPACITY_BYTES
        if overflow > 0:  # the oldest bytes are overwritten, alignment is lost
            del self.fifo[:overflow]
            self.regs[reg.INT_STATUS] |= reg.INT_STATUS_FIFO_OFLOW
        self._set_fifo_count()

    def _pop_fifo(self) -> int:
        if not self.fifo:
            return 0xFF  # reading an empty FIFO returns the last byte on the chip; 0xFF is as wrong
        value = self.fifo.pop(0)
        self._set_fifo_count()
        return value

    def _set_fifo_count(self) -> None:
        n = len(self.fifo)
        self.regs[reg.FIFO_COUNTH] = (n >> 8) & 0xFF
        self.regs[reg.FIFO_COUNTL] = n & 0xFF


class VirtualSMBus(Closing):
    """The ``smbus2.SMBus`` methods a driver uses, routed to virtual devices by 7-bit address.

    ``devices`` maps address → an object with ``read_register``, ``read_block``, ``write_register``,
    ``write_block`` and ``check_transfer`` (see :class:`VirtualMPU6050`). Counts every transfer in
    ``transfers``. ``bus_number`` is only for ``repr``.

    Example::

        bus = VirtualSMBus({0x68: chip})
        bus.read_byte_data(0x68, 0x75)   # -> 0x68
    """

    def __init__(self, devices: Mapping[int, Any] | None = None, bus_number: int = 1):
        self.devices: dict[int, Any] = dict(devices or {})
        self.bus_number = bus_number
        self.transfers = 0
        self.fd: int | None = -1  # smbus2 exposes fd; -1 means "open, not a real file"

    def _device(self, i2c_addr: int) -> Any:
        if self.fd is None:
            raise OSError(errno.EBADF, "virtual SMBus is closed")
        self.transfers += 1
        dev = self.devices.get(i2c_addr)
        if dev is None:
            raise i2c_nack()
        dev.check_transfer()
        return dev

    def read_byte_data(self, i2c_addr: int, register: int, force: bool | None = None) -> int:
        return self._device(i2c_addr).read_register(register)

    def write_byte_data(self, i2c_addr: int, register: int, value: int, force: bool | None = None) -> None:
        self._device(i2c_addr).write_register(register, value)

    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int, force: bool | None = None) -> list[int]:
        if length > 32:
            raise ValueError("Desired block length over 32 bytes")  # smbus2's own limit and message
        return self._device(i2c_addr).read_block(register, length)

    def write_i2c_block_data(self, i2c_addr: int, register: int, data: list[int], force: bool | None = None) -> None:
        if len(data) > 32:
            raise ValueError("Data length cannot exceed 32 bytes")
        self._device(i2c_addr).write_block(register, list(data))

    def read_word_data(self, i2c_addr: int, register: int, force: bool | None = None) -> int:
        lo, hi = self._device(i2c_addr).read_block(register, 2)  # SMBus words are little-endian
        return lo | (hi << 8)

    def close(self) -> None:
        self.fd = None

    def __repr__(self) -> str:
        return f"VirtualSMBus({self.bus_number}, devices={[hex(a) for a in self.devices]})"
