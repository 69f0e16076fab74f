"""InvenSense MPU-6050 accelerometer + gyroscope over an ``smbus2.SMBus``-like I2C bus.

The driver takes its bus (``smbus2.SMBus(1)`` on a Pi, ``hil_sim.devices.VirtualSMBus`` in tests) and
speaks the register protocol of the MPU-6000/6050 Register Map (RM-MPU-6000A-00 rev 4.2): WHO_AM_I
probe, reset and wake with the PLL clock, sample-rate divider, digital low-pass filter, full-scale
ranges with the datasheet sensitivities, the 14-byte burst at ACCEL_XOUT_H (0x3B) and optionally the
FIFO with overflow detection.

Units: specific force in m/s² (at rest, level, +Z up reads about +9.81), angular rate in rad/s,
temperature in °C, time in seconds of the injected clock.

Wiring (Pi): VCC → 3V3 (pin 1), GND → pin 6, SDA → GPIO2 (pin 3), SCL → GPIO3 (pin 5); AD0 low gives
address 0x68, AD0 high 0x69. Enable I2C (``raspi-config``) and check with ``i2cdetect -y 1``.

Safety: a bus error (``OSError`` EIO/EREMOTEIO...) is retried ``retries`` times, then raised as
:class:`~edge.errors.OperationError` with the cause; the first sample after a failed read is marked
invalid (the chip may have browned out and reset, so the driver re-verifies its configuration
before trusting data again). A burst that repeats bit for bit ``stuck_after`` times is marked stuck.

Reset detection: a brown-out can reset the chip without any transfer failing; it then sleeps at its
reset values (PWR_MGMT_1 0x40, configuration 0, data registers 0) and its zeros would decode as
"free fall". The driver catches it two ways, both in :meth:`MPU6050.read`:

- a burst whose accelerometer reads exactly 0 on all three axes (a powered chip's noise makes that
  practically impossible, even in free fall) triggers an immediate read-back of the configuration;
  every power-on reset zeroes the data registers, so it is found by the first read after it;
- every ``config_check_every`` samples (default 100) the configuration is read back anyway, which
  finds a register changed while the data stayed plausible (a glitch, a partial reset).

Cost: the read-back is two transfers, PWR_MGMT_1 (1 byte) and SMPLRT_DIV..ACCEL_CONFIG (one 4-byte
burst), about 100 bit-times: 0.25 ms at 400 kHz, 1 ms at the Pi's default 100 kHz (a sample's burst is
160 bit-times); once per 100 samples that is 2.5 µs (10 µs) per sample, under 1 % more bus time. On a
mismatch the sample is ``valid=False, status="reset"`` (NaN values, the register in ``error``), the
set-up runs again (``stats.resets_detected``, ``stats.reinits``) and samples are ``settling`` until the
chip's first sample under the restored settings (one sample period, within the set-up's 10 ms PLL wait
at 100 Hz and above), then valid at their scale. Zero data with the configuration intact is ``no_data``.
All three are invalid, so a controller's failsafe acts. :meth:`MPU6050.read_fifo` runs no such check.

Example::

    from smbus2 import SMBus
    with MPU6050(SMBus(1), dlpf_cfg=3, sample_rate_hz=200) as imu:
        imu.calibrate_gyro()
        sample = imu.read()   # ImuSample(t_s, accel_mps2, gyro_rads, temp_c, valid, status, seq)
"""

from __future__ import annotations

import math
import struct
from typing import Any

import numpy as np

from edge.clock import Clock, MonotonicClock
from edge.drivers import mpu6050_regs as reg
from edge.drivers.mpu6050_samples import FifoBatch, ImuSample, ImuStats
from edge.drivers.orientation import orientation_matrix
from edge.errors import EdgeValueError, InitialisationError, OperationError
from edge.lifecycle import Closing

# The driver's FIFO set-up: accel + gyro, 12 bytes per sample, no temperature.
FIFO_EN_ACCEL_GYRO = reg.FIFO_EN_XG | reg.FIFO_EN_YG | reg.FIFO_EN_ZG | reg.FIFO_EN_ACCEL
FIFO_PACKET_BYTES = 12
SMBUS_BLOCK_MAX = 32  # smbus2's limit on one block transfer

_BURST = struct.Struct(">7h")
_ZERO_ACCEL = bytes(6)  # ACCEL_XOUT_H..ACCEL_ZOUT_L all zero: the reset value, never a powered chip's reading
_NO_MEASUREMENT = frozenset({"reset", "no_data", "settling"})  # statuses whose bytes are not a measurement: values NaN
# SMPLRT_DIV, CONFIG, GYRO_CONFIG, ACCEL_CONFIG: adjacent, so written one by one and read back in one burst
_CONFIG_BLOCK = (reg.SMPLRT_DIV, reg.CONFIG, reg.GYRO_CONFIG, reg.ACCEL_CONFIG)
_FIFO_PACKET = struct.Struct(">6h")


def _check_settings(accel_range_g: int, gyro_range_dps: int, dlpf_cfg: int, retries: int, config_check_every: int) -> None:
    if accel_range_g not in reg.ACCEL_RANGES:
        raise EdgeValueError(f"accel_range_g must be one of {sorted(reg.ACCEL_RANGES)}, got {accel_range_g}")
    if gyro_range_dps not in reg.GYRO_RANGES:
        raise EdgeValueError(f"gyro_range_dps must be one of {sorted(reg.GYRO_RANGES)}, got {gyro_range_dps}")
    if dlpf_cfg not in reg.DLPF_TABLE:
        raise EdgeValueError(f"dlpf_cfg must be 0..6, got {dlpf_cfg}")
    if retries < 0:
        raise EdgeValueError(f"retries must be >= 0, got {retries}")
    if not isinstance(config_check_every, int) or config_check_every < 0:
        raise EdgeValueError(
            f"config_check_every must be a whole number of samples >= 0 (0 disables the periodic check), "
            f"got {config_check_every!r}"
        )


def _sample_rate_divider(dlpf_cfg: int, sample_rate_hz: float) -> tuple[int, float]:
    """SMPLRT_DIV for the nearest rate to ``sample_rate_hz`` (rate = gyro output rate / (1 + div)), and
    that rate in Hz."""
    gyro_rate_hz = reg.DLPF_TABLE[dlpf_cfg][4]
    if not 0 < sample_rate_hz <= gyro_rate_hz:
        raise EdgeValueError(
            f"sample_rate_hz must be in (0, {gyro_rate_hz}] for dlpf_cfg={dlpf_cfg}, got {sample_rate_hz}"
        )
    divider = min(255, max(0, round(gyro_rate_hz / sample_rate_hz) - 1))
    return divider, gyro_rate_hz / (1 + divider)


class MPU6050(Closing):
    """MPU-6050 driver over an ``smbus2.SMBus``-like bus (``read_byte_data``, ``write_byte_data``,
    ``read_i2c_block_data``).

    Parameters: ``accel_range_g`` in {2, 4, 8, 16}; ``gyro_range_dps`` in {250, 500, 1000, 2000};
    ``dlpf_cfg`` 0..6 (bandwidth/delay per :data:`~edge.drivers.mpu6050_regs.DLPF_TABLE`);
    ``sample_rate_hz`` sets SMPLRT_DIV (rate = gyro output rate / (1 + div)); ``orientation`` maps
    sensor to body axes (:func:`~edge.drivers.orientation.orientation_matrix`); ``retries`` bounded
    retries per bus transfer; ``stuck_after`` identical bursts before a sample is marked stuck (0
    disables); ``config_check_every`` samples between read-backs of the configuration (0 disables
    the periodic one; an all-zero burst still triggers one: see the module's "Reset detection");
    ``bus_name`` only names the bus in error messages.
    """

    def __init__(
        self,
        bus: Any,
        address: int = 0x68,
        *,
        accel_range_g: int = 2,
        gyro_range_dps: int = 250,
        dlpf_cfg: int = 3,
        sample_rate_hz: float = 1000.0,
        orientation: Any = None,
        retries: int = 3,
        stuck_after: int = 25,
        config_check_every: int = 100,
        clock: Clock | None = None,
        bus_name: str = "/dev/i2c-1",
    ):
        self._bus = None
        _check_settings(accel_range_g, gyro_range_dps, dlpf_cfg, retries, config_check_every)
        self.smplrt_div, self.sample_rate_hz = _sample_rate_divider(dlpf_cfg, sample_rate_hz)
        self.address = int(address)
        self.bus_name = bus_name
        self.clock = clock if clock is not None else MonotonicClock()
        self.retries = int(retries)
        self.stuck_after = int(stuck_after)
        self.config_check_every = config_check_every
        self._since_check = 0  # samples read since the last configuration read-back
        self._fresh_data_from_s = -math.inf  # set by _configure(): when the first sample under it is due
        self.accel_range_g = accel_range_g
        self.gyro_range_dps = gyro_range_dps
        self.dlpf_cfg = dlpf_cfg
        self.rotation = orientation_matrix(orientation)
        afs_sel, accel_lsb = reg.ACCEL_RANGES[accel_range_g]
        fs_sel, gyro_lsb = reg.GYRO_RANGES[gyro_range_dps]
        self._expected_config = {
            reg.PWR_MGMT_1: reg.CLKSEL_PLL_XGYRO,
            reg.SMPLRT_DIV: self.smplrt_div,
            reg.CONFIG: dlpf_cfg,
            reg.GYRO_CONFIG: fs_sel << reg.FS_SEL_SHIFT,
            reg.ACCEL_CONFIG: afs_sel << reg.FS_SEL_SHIFT,
        }
        self._set_scales(accel_lsb, gyro_lsb)
        self.gyro_bias_rads = np.zeros(3)
        self.stats = ImuStats()
        self._seq = 0
        self._recovering = False
        self._last_raw: bytes | None = None
        self._repeat_count = 0
        self._fifo_enabled = False
        self._bus = bus
        try:
            self._initialise()
        except BaseException:
            self._bus = None
            raise

    def _set_scales(self, accel_lsb_per_g: float, gyro_lsb_per_dps: float) -> None:
        # Body-frame scale matrices: one matmul turns raw counts into physical units.
        self._accel_scale = self.rotation * (reg.STANDARD_GRAVITY_MPS2 / accel_lsb_per_g)
        self._gyro_scale = self.rotation * (math.pi / 180.0 / gyro_lsb_per_dps)
        # One 7x7 affine map turns the burst's counts (ax ay az t gx gy gz) into (accel, temp, gyro):
        # a single matmul per sample instead of slicing and scaling each part.
        self._decode_matrix = np.zeros((7, 7))
        self._decode_matrix[0:3, 0:3] = self._accel_scale
        self._decode_matrix[3, 3] = 1.0 / reg.TEMP_LSB_PER_C
        self._decode_matrix[4:7, 4:7] = self._gyro_scale
        self._decode_offset = np.zeros(7)  # the temperature offset and gyro bias: see gyro_bias_rads

    # ---- lifecycle -------------------------------------------------------------------------
    def close(self) -> None:
        """Put the chip to sleep and release the bus reference. Safe to call twice. The bus itself
        belongs to the caller (it may carry other devices) and is not closed."""
        bus, self._bus = self._bus, None
        if bus is not None:
            try:
                bus.write_byte_data(self.address, reg.PWR_MGMT_1, reg.PWR_MGMT_1_SLEEP)
            except OSError:
                pass  # closing after a dead bus must not raise

    # ---- bus access with bounded retries -----------------------------------------------------
    def _transfer(self, what: str, method: str, *args):
        if self._bus is None:
            raise OperationError(f"MPU-6050 at 0x{self.address:02x} on {self.bus_name} is closed; open a new driver")
        fn = getattr(self._bus, method)
        last: OSError | None = None
        for attempt in range(self.retries + 1):
            try:
                return fn(self.address, *args)
            except OSError as exc:
                last = exc
                if attempt < self.retries:
                    self.stats.retries += 1
        self.stats.failures += 1
        self._recovering = True
        err = OperationError(
            f"MPU-6050 at 0x{self.address:02x} on {self.bus_name}: {what} failed {self.retries + 1} times "
            f"({last}); check wiring, pull-ups and bus speed, and `i2cdetect -y 1`"
        )
        raise err from last

    def _read_reg(self, register: int) -> int:
        return self._transfer(f"read of register 0x{register:02x}", "read_byte_data", register)

    def _write_reg(self, register: int, value: int) -> None:
        self._transfer(f"write of 0x{value:02x} to register 0x{register:02x}", "write_byte_data", register, value)

    def _read_block(self, register: int, length: int) -> list[int]:
        return self._transfer(f"read of {length} bytes at 0x{register:02x}", "read_i2c_block_data", register, length)

    # ---- set-up -------------------------------------------------------------------------
    def _initialise(self) -> None:
        try:
            who = self._bus.read_byte_data(self.address, reg.WHO_AM_I)
        except OSError as exc:
            raise InitialisationError(
                f"no MPU-6050 answered at address 0x{self.address:02x} on {self.bus_name} ({exc}); "
                "check power and wiring (SDA GPIO2, SCL GPIO3), the AD0 level (0x68 low, 0x69 high), "
                "and run `i2cdetect -y 1`"
            ) from exc
        if who != reg.WHO_AM_I_VALUE:
            raise InitialisationError(
                f"expected WHO_AM_I 0x{reg.WHO_AM_I_VALUE:02x} at address 0x{self.address:02x} on {self.bus_name}, "
                f"read 0x{who:02x}; this is not an MPU-6050 (0x70 is an MPU-6500, 0x71 an MPU-9250); "
                "check the part and `i2cdetect -y 1`"
            )
        self._write_reg(reg.PWR_MGMT_1, reg.PWR_MGMT_1_DEVICE_RESET)
        self.clock.sleep(0.100)  # the register map asks for 100 ms after DEVICE_RESET
        self._configure()

    def _configure(self) -> None:
        # Rate, filter and ranges first: after a reset the chip sleeps (its registers take writes), so it
        # never takes a sample at the reset values' ±2 g / ±250 °/s, which the driver would misread.
        for register in _CONFIG_BLOCK:
            self._write_reg(register, self._expected_config[register])
        # Then wake with the PLL on the X gyro as clock: more stable than the internal 8 MHz oscillator.
        self._write_reg(reg.PWR_MGMT_1, reg.CLKSEL_PLL_XGYRO)
        # A chip that was awake (disturbed, not reset) may hold a sample taken under the old settings
        # until its next sample: data before then is not trusted.
        self._fresh_data_from_s = self.clock.now() + 1.0 / self.sample_rate_hz
        self.clock.sleep(0.010)
        mismatch = self._config_mismatch()
        if mismatch is not None:
            register, got, expected = mismatch
            raise InitialisationError(
                f"MPU-6050 at 0x{self.address:02x} on {self.bus_name}: register 0x{register:02x} reads "
                f"0x{got:02x} after writing 0x{expected:02x}; the chip is not accepting writes "
                "(check power and bus noise)"
            )
        if self._fifo_enabled:
            self.enable_fifo()

    def _config_mismatch(self) -> tuple[int, int, int] | None:
        """(register, value read, value expected) of the first configuration register that is not what
        the driver wrote, or None. Two transfers: PWR_MGMT_1, then SMPLRT_DIV..ACCEL_CONFIG in one burst."""
        got = {reg.PWR_MGMT_1: self._read_reg(reg.PWR_MGMT_1)}
        got.update(zip(_CONFIG_BLOCK, self._read_block(_CONFIG_BLOCK[0], len(_CONFIG_BLOCK)), strict=True))
        for register, expected in self._expected_config.items():
            if got[register] != expected:
                return register, got[register], expected
        return None

    def _reinitialise(self, mismatch: tuple[int, int, int]) -> str:
        """Run the set-up again after ``mismatch`` (see :meth:`_config_mismatch`); returns what was
        found, for the sample's ``error``. A chip that refuses the set-up raises OperationError (so
        :meth:`try_read` keeps its loop) and the next read verifies again."""
        register, got, expected = mismatch
        self.stats.resets_detected += 1
        self.stats.reinits += 1
        try:
            self._configure()
        except InitialisationError as exc:
            self._recovering = True
            raise OperationError(f"{exc}; re-initialising after a reset failed, retrying at the next read") from exc
        self._last_raw, self._repeat_count = None, 0
        return (
            f"MPU-6050 at 0x{self.address:02x} on {self.bus_name} was reset or disturbed behind the driver "
            f"(register 0x{register:02x} read 0x{got:02x}, expected 0x{expected:02x}; a brown-out?) and has been "
            "re-initialised; check the supply, its decoupling and the wiring if this repeats"
        )

    # ---- reading ----------------------------------------------------------------------------
    def read(self) -> ImuSample:
        """Read and decode one sample (14-byte burst at 0x3B). Raises
        :class:`~edge.errors.OperationError` after ``retries`` failed attempts; the next sample after
        that is returned with ``valid=False, status="recovering"``."""
        if self._recovering:
            self._recover()
        raw = bytes(self._read_block(reg.ACCEL_XOUT_H, 14))
        t_s = self.clock.now()
        self.stats.reads += 1
        self._seq += 1
        status, error = self._judge(raw, t_s)
        self._last_raw = raw
        return self._decode(raw, t_s, status, error)

    def _judge(self, raw: bytes, t_s: float) -> tuple[str, str]:
        """The status of a fresh burst before decoding, and why for an invalid one: recovery, the reset
        checks of the module's "Reset detection", then the stuck test."""
        if self._recovering:
            self._recovering = False
            return "recovering", ""
        self._since_check += 1
        zero_accel = raw[:6] == _ZERO_ACCEL
        if zero_accel or (self.config_check_every and self._since_check >= self.config_check_every):
            self.stats.config_checks += 1
            self._since_check = 0
            mismatch = self._config_mismatch()
            if mismatch is not None:
                return "reset", self._reinitialise(mismatch)
            if zero_accel:
                return "no_data", (
                    "the accelerometer reads exactly 0 on every axis with the configuration intact: the chip "
                    "is not sampling (just woken or re-initialised); wait one sample period"
                )
        if t_s < self._fresh_data_from_s:
            return "settling", "within one sample period of (re)configuring: the data may predate the settings"
        if self.stuck_after and raw == self._last_raw:
            self._repeat_count += 1
            if self._repeat_count >= self.stuck_after:
                return "stuck", f"the burst repeated bit for bit {self._repeat_count} times: the chip stopped sampling"
        else:
            self._repeat_count = 0
        return "ok", ""

    def try_read(self) -> ImuSample:
        """Like :meth:`read` but a bus failure returns an invalid sample (``status="bus_error"``,
        NaN values, the error text) instead of raising: for loops that must keep their rate."""
        try:
            return self.read()
        except OperationError as exc:
            self._seq += 1
            self.stats.invalid += 1
            nan3 = np.full(3, np.nan)
            return ImuSample(self.clock.now(), nan3, nan3.copy(), math.nan, False, "bus_error", self._seq, str(exc))

    @property
    def gyro_bias_rads(self) -> np.ndarray:
        """The gyro bias (body frame, rad/s) subtracted from every sample; set by :meth:`calibrate_gyro`."""
        return self._gyro_bias_rads

    @gyro_bias_rads.setter
    def gyro_bias_rads(self, bias: Any) -> None:
        self._gyro_bias_rads = np.array(bias, dtype=float).reshape(3)
        self._decode_offset[3] = reg.TEMP_OFFSET_C
        self._decode_offset[4:7] = -self._gyro_bias_rads

    def _decode(self, raw: bytes, t_s: float, status: str, error: str = "") -> ImuSample:
        if status in _NO_MEASUREMENT:
            self.stats.invalid += 1
            nan3 = np.full(3, np.nan)
            return ImuSample(t_s, nan3, nan3.copy(), math.nan, False, status, self._seq, error)
        counts = _BURST.unpack(raw)
        if status == "ok" and (32767 in counts or -32768 in counts):  # cheap test first, then without temp
            axes = counts[:3] + counts[4:]
            if 32767 in axes or -32768 in axes:
                status = "saturated"
        values = self._decode_matrix @ np.array(counts, dtype=float) + self._decode_offset
        accel, temp_c, gyro = values[0:3], float(values[3]), values[4:7]
        valid = status in ("ok", "saturated")
        if not valid:
            self.stats.invalid += 1
        return ImuSample(t_s, accel, gyro, temp_c, valid, status, self._seq, error)

    def _recover(self) -> None:
        # After a failure the chip may have reset (brown-out): it then sleeps with default ranges
        # and its data would be zeros or wrong-scaled. Verify, and re-initialise if needed.
        mismatch = self._config_mismatch()
        if mismatch is not None:
            self._reinitialise(mismatch)

    def calibrate_gyro(self, n_samples: int = 200, max_std_rads: float = 0.01) -> np.ndarray:
        """Measure the gyro bias at rest (the robot must be still) and subtract it from then on.

        Reads ``n_samples`` at the sample rate and raises :class:`~edge.errors.EdgeValueError` if the
        rate spread shows motion (std above ``max_std_rads`` on any axis). Returns the bias in rad/s.
        """
        if n_samples < 10:
            raise EdgeValueError(f"n_samples must be >= 10 for a bias estimate, got {n_samples}")
        previous = self.gyro_bias_rads
        self.gyro_bias_rads = np.zeros(3)
        rates = []
        period_s = 1.0 / self.sample_rate_hz
        try:
            next_s = self.clock.now()
            while len(rates) < n_samples:
                next_s += period_s
                self.clock.sleep_until(next_s)
                sample = self.read()
                if sample.valid:
                    rates.append(sample.gyro_rads)
        except BaseException:
            self.gyro_bias_rads = previous
            raise
        rates_arr = np.array(rates)
        spread = rates_arr.std(axis=0)
        if np.any(spread > max_std_rads):
            self.gyro_bias_rads = previous
            raise EdgeValueError(
                f"gyro calibration needs the sensor at rest: rate std {np.round(spread, 4).tolist()} rad/s "
                f"exceeds {max_std_rads} rad/s; keep the robot still and retry"
            )
        self.gyro_bias_rads = rates_arr.mean(axis=0)
        return self.gyro_bias_rads.copy()

    # ---- FIFO ------------------------------------------------------------------------------
    def enable_fifo(self) -> None:
        """Route accel + gyro samples (12 bytes each, no temperature) into the 1024-byte FIFO."""
        self._write_reg(reg.USER_CTRL, reg.USER_CTRL_FIFO_RESET)
        self._write_reg(reg.FIFO_EN, FIFO_EN_ACCEL_GYRO)
        self._write_reg(reg.USER_CTRL, reg.USER_CTRL_FIFO_EN)
        self._read_reg(reg.INT_STATUS)  # clear a stale overflow flag
        self._fifo_enabled = True

    def read_fifo(self, max_samples: int | None = None) -> FifoBatch:
        """Drain whole packets from the FIFO, at most ``max_samples`` (the rest wait for the next call;
        they still count toward the age of those read: see :class:`FifoBatch`). On overflow
        (INT_STATUS.FIFO_OFLOW) the FIFO's packet alignment is lost (1024 is not a multiple of 12), so it
        is reset and an empty batch with ``overflowed=True`` is returned: samples were lost and the
        caller must know."""
        if max_samples is not None and (isinstance(max_samples, bool) or not isinstance(max_samples, int)
                                        or max_samples < 0):
            raise EdgeValueError(f"max_samples must be None or a whole number >= 0, got {max_samples!r}")
        if not self._fifo_enabled:
            raise OperationError("read_fifo() needs enable_fifo() first")
        status = self._read_reg(reg.INT_STATUS)
        count_hl = self._read_block(reg.FIFO_COUNTH, 2)
        t_s = self.clock.now()
        count = (count_hl[0] << 8) | count_hl[1]
        if status & reg.INT_STATUS_FIFO_OFLOW or count >= reg.FIFO_CAPACITY_BYTES:
            self.stats.fifo_overflows += 1
            self._write_reg(reg.USER_CTRL, reg.USER_CTRL_FIFO_RESET | reg.USER_CTRL_FIFO_EN)
            empty = np.zeros((0, 3))
            return FifoBatch(np.zeros(0), empty, empty.copy(), True)
        waiting = count // FIFO_PACKET_BYTES
        n = waiting if max_samples is None else min(waiting, max_samples)
        data = bytearray()
        remaining = n * FIFO_PACKET_BYTES
        while remaining:
            chunk = min(remaining, SMBUS_BLOCK_MAX - SMBUS_BLOCK_MAX % FIFO_PACKET_BYTES)
            data += bytes(self._read_block(reg.FIFO_R_W, chunk))
            remaining -= chunk
        counts = np.array([_FIFO_PACKET.unpack_from(data, i * FIFO_PACKET_BYTES) for i in range(n)], dtype=float).reshape(n, 6)
        accel = counts[:, 0:3] @ self._accel_scale.T
        gyro = counts[:, 3:6] @ self._gyro_scale.T - self.gyro_bias_rads
        # Sample i of this batch has (waiting - 1 - i) newer ones behind it in the FIFO, the leftovers of a
        # partial drain included; the newest waiting one is dated at the read (it is 0..1 period old).
        times = t_s - (waiting - 1 - np.arange(n)) / self.sample_rate_hz
        self.stats.reads += n
        return FifoBatch(times, accel, gyro, False)

    def __repr__(self) -> str:
        return (
            f"MPU6050(address=0x{self.address:02x}, bus={self.bus_name!r}, ±{self.accel_range_g} g, "
            f"±{self.gyro_range_dps} °/s, dlpf={self.dlpf_cfg}, {self.sample_rate_hz:g} Hz)"
        )


def open_mpu6050(bus_number: int = 1, address: int = 0x68, **kwargs: Any) -> MPU6050:
    """Open the real chip on ``/dev/i2c-<bus_number>`` through smbus2 (the device-side factory).
    The driver does not own the bus: close it with ``imu.close(); bus.close()``, or keep using it."""
    try:
        from smbus2 import SMBus
    except ImportError as exc:
        from edge.errors import missing_extra

        raise missing_extra("smbus2", "drivers", exc) from exc
    try:
        bus = SMBus(bus_number)
    except OSError as exc:
        raise InitialisationError(
            f"cannot open /dev/i2c-{bus_number} ({exc}); enable I2C with raspi-config and check `ls /dev/i2c-*`"
        ) from exc
    try:
        return MPU6050(bus, address, bus_name=f"/dev/i2c-{bus_number}", **kwargs)
    except BaseException:
        bus.close()
        raise

