"""The MPU-6050 register map the driver speaks: addresses, bit fields, sensitivities and the DLPF table.

From the InvenSense MPU-6000/MPU-6050 Register Map and Descriptions (RM-MPU-6000A-00 rev 4.2), whose
sections are titled by decimal register number ("Register 107 – Power Management 1"): the comments
name them that way. Only the registers and fields :mod:`edge.drivers.mpu6050` speaks are here.

The virtual chip (``hil_sim.devices.mpu6050_regmap``) keeps its own copy written from the same
document, and ``tests/hil/test_devices_mpu6050_regmap.py`` compares the two, so a wrong constant here
fails a test instead of being answered by a simulator that read it from this file.
"""

from __future__ import annotations

# Register addresses (section 3, the register map table).
SMPLRT_DIV = 0x19
CONFIG = 0x1A
GYRO_CONFIG = 0x1B
ACCEL_CONFIG = 0x1C
FIFO_EN = 0x23
INT_STATUS = 0x3A
ACCEL_XOUT_H = 0x3B  # the 14-byte burst: accel x y z, temperature, gyro x y z (int16, high byte first)
TEMP_OUT_H = 0x41
GYRO_XOUT_H = 0x43
USER_CTRL = 0x6A
PWR_MGMT_1 = 0x6B
FIFO_COUNTH = 0x72
FIFO_R_W = 0x74
WHO_AM_I = 0x75

WHO_AM_I_VALUE = 0x68  # Register 117: the upper six bits of the 7-bit address, whatever AD0 is

# Bit fields.
PWR_MGMT_1_DEVICE_RESET = 0x80  # Register 107
PWR_MGMT_1_SLEEP = 0x40
CLKSEL_PLL_XGYRO = 0x01
USER_CTRL_FIFO_EN = 0x40  # Register 106
USER_CTRL_FIFO_RESET = 0x04
FIFO_EN_TEMP = 0x80  # Register 35: which data registers the FIFO takes, written in register order
FIFO_EN_XG = 0x40
FIFO_EN_YG = 0x20
FIFO_EN_ZG = 0x10
FIFO_EN_ACCEL = 0x08
INT_STATUS_FIFO_OFLOW = 0x10  # Register 58
FS_SEL_SHIFT = 3  # Register 27 GYRO_CONFIG[4:3] (FS_SEL), Register 28 ACCEL_CONFIG[4:3] (AFS_SEL)

FIFO_CAPACITY_BYTES = 1024  # Register 116 (FIFO_R_W): a 1024-byte FIFO

# Sensitivities (Registers 59-64 accelerometer, 65-66 temperature, 67-72 gyroscope).
STANDARD_GRAVITY_MPS2 = 9.80665  # the g of "LSB/g"
#: full scale in g -> (AFS_SEL, LSB per g)
ACCEL_RANGES = {2: (0, 16384.0), 4: (1, 8192.0), 8: (2, 4096.0), 16: (3, 2048.0)}
#: full scale in °/s -> (FS_SEL, LSB per °/s)
GYRO_RANGES = {250: (0, 131.0), 500: (1, 65.5), 1000: (2, 32.8), 2000: (3, 16.4)}
TEMP_LSB_PER_C = 340.0  # temperature °C = TEMP_OUT / 340 + 36.53
TEMP_OFFSET_C = 36.53

#: Register 26 CONFIG.DLPF_CFG -> (accel bandwidth Hz, accel delay s, gyro bandwidth Hz, gyro delay s,
#: gyro output rate Hz)
DLPF_TABLE = {
    0: (260.0, 0.0, 256.0, 0.00098, 8000.0),
    1: (184.0, 0.0020, 188.0, 0.0019, 1000.0),
    2: (94.0, 0.0030, 98.0, 0.0028, 1000.0),
    3: (44.0, 0.0049, 42.0, 0.0048, 1000.0),
    4: (21.0, 0.0085, 20.0, 0.0083, 1000.0),
    5: (10.0, 0.0138, 10.0, 0.0134, 1000.0),
    6: (5.0, 0.0190, 5.0, 0.0186, 1000.0),
}
