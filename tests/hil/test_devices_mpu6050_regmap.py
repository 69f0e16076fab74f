"""The driver's MPU-6050 register map against the virtual chip's, each written from RM-MPU-6000A-00 rev 4.2.

The virtual chip does not read the driver's constants, so a wrong one in the driver (an address, a bit,
a sensitivity, a DLPF delay) fails here by name, and fails the closed-loop tests against the chip.
"""

from __future__ import annotations

import pytest

from edge.drivers import mpu6050, mpu6050_regs
from hil_sim.devices import mpu6050_regmap

#: driver constants the virtual chip has no use for, and why
NOT_MODELLED = {"CLKSEL_PLL_XGYRO": "the chip does not model clock sources"}


def _constants(module) -> dict[str, object]:
    return {k: v for k, v in vars(module).items() if k.isupper() and isinstance(v, (int, float))}


@pytest.mark.parametrize("name", sorted(set(_constants(mpu6050_regs)) - set(NOT_MODELLED)))
def test_every_driver_constant_has_the_chips_value(name):
    assert hasattr(mpu6050_regmap, name), f"the virtual chip's map has no {name}: add it from the register map"
    assert getattr(mpu6050_regs, name) == getattr(mpu6050_regmap, name), name


def test_full_scale_ranges_and_sensitivities_agree():
    chip_accel = {g: (code, lsb) for code, (g, lsb) in
                  enumerate(zip(mpu6050_regmap.ACCEL_FULL_SCALE_G, mpu6050_regmap.ACCEL_LSB_PER_G, strict=True))}
    chip_gyro = {dps: (code, lsb) for code, (dps, lsb) in
                 enumerate(zip(mpu6050_regmap.GYRO_FULL_SCALE_DPS, mpu6050_regmap.GYRO_LSB_PER_DPS, strict=True))}
    assert mpu6050_regs.ACCEL_RANGES == chip_accel
    assert mpu6050_regs.GYRO_RANGES == chip_gyro


def test_dlpf_table_agrees():
    for cfg, (a_bw, a_delay, g_bw, g_delay, gyro_rate_hz) in mpu6050_regs.DLPF_TABLE.items():
        assert mpu6050_regmap.DLPF[cfg] == (a_bw, a_delay, g_bw, g_delay), cfg
        assert mpu6050_regmap.gyro_output_rate_hz(cfg) == gyro_rate_hz, cfg
    assert set(mpu6050_regs.DLPF_TABLE) == set(mpu6050_regmap.DLPF)


def test_driver_fifo_packet_is_what_the_chip_writes():
    assert mpu6050_regmap.fifo_packet_bytes(mpu6050.FIFO_EN_ACCEL_GYRO) == mpu6050.FIFO_PACKET_BYTES == 12


def test_reset_values_are_the_documents():
    # Section 3: every register resets to 0x00 except PWR_MGMT_1 (0x40, asleep) and WHO_AM_I (0x68).
    assert mpu6050_regmap.RESET_VALUES == {0x6B: 0x40, 0x75: 0x68}
    assert mpu6050_regmap.RESET_VALUES[mpu6050_regs.PWR_MGMT_1] == mpu6050_regs.PWR_MGMT_1_SLEEP
    assert mpu6050_regmap.RESET_VALUES[mpu6050_regs.WHO_AM_I] == mpu6050_regs.WHO_AM_I_VALUE
