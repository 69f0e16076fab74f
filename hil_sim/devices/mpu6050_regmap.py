"""The MPU-6050's registers as the virtual chip (:class:`hil_sim.devices.i2c.VirtualMPU6050`) knows them.

Written from the InvenSense MPU-6000/MPU-6050 Register Map and Descriptions (RM-MPU-6000A-00 rev 4.2),
not imported from the driver: the driver's own map (:mod:`edge.drivers.mpu6050_regs`) is checked
against this one by ``tests/hil/test_devices_mpu6050_regmap.py``, so a wrong constant in the driver
meets a chip that disagrees instead of one that read the same mistake. The document titles its
sections by decimal register number; the comments name them that way. Only what the virtual chip
models is here (no self-test, DMP, motion interrupts or auxiliary I2C master).
"""

from __future__ import annotations

# Register addresses (section 3, the register map table).
SMPLRT_DIV = 0x19  # Register 25: sample rate = gyro output rate / (1 + SMPLRT_DIV)
CONFIG = 0x1A  # Register 26: DLPF_CFG in bits 2:0
GYRO_CONFIG = 0x1B  # Register 27: FS_SEL in bits 4:3
ACCEL_CONFIG = 0x1C  # Register 28: AFS_SEL in bits 4:3
FIFO_EN = 0x23  # Register 35
INT_STATUS = 0x3A  # Register 58
ACCEL_XOUT_H = 0x3B  # Registers 59-64: ACCEL_XOUT_H .. ACCEL_ZOUT_L
TEMP_OUT_H = 0x41  # Registers 65-66
GYRO_XOUT_H = 0x43  # Registers 67-72: GYRO_XOUT_H .. GYRO_ZOUT_L
GYRO_ZOUT_L = 0x48
SIGNAL_PATH_RESET = 0x68  # Register 104: resets the signal paths only (see the chip's write_register)
USER_CTRL = 0x6A  # Register 106
PWR_MGMT_1 = 0x6B  # Register 107
FIFO_COUNTH = 0x72  # Registers 114-115: FIFO_COUNT[15:8], FIFO_COUNT[7:0]
FIFO_COUNTL = 0x73
FIFO_R_W = 0x74  # Register 116
WHO_AM_I = 0x75  # Register 117

REGISTER_COUNT = 0x80  # addresses 0x00..0x7F: section 3 lists nothing above WHO_AM_I (117, 0x75)
DATA_BYTES = GYRO_ZOUT_L - ACCEL_XOUT_H + 1  # 14: the sensor data registers
WHO_AM_I_VALUE = 0x68
#: section 3: "The reset value is 0x00 for all registers other than ... Register 107: 0x40. Register 117: 0x68."
RESET_VALUES = {PWR_MGMT_1: 0x40, WHO_AM_I: WHO_AM_I_VALUE}
READ_ONLY = frozenset(range(ACCEL_XOUT_H, GYRO_ZOUT_L + 1)) | {INT_STATUS, FIFO_COUNTH, FIFO_COUNTL, WHO_AM_I}

# Bit fields.
PWR_MGMT_1_DEVICE_RESET = 0x80  # Register 107 bit 7: restores every reset value
PWR_MGMT_1_SLEEP = 0x40  # bit 6
USER_CTRL_FIFO_EN = 0x40  # Register 106 bit 6
USER_CTRL_FIFO_RESET = 0x04  # bit 2, self-clearing
USER_CTRL_SIG_COND_RESET = 0x01  # bit 0, self-clearing: resets the signal paths and clears the sensor registers
INT_STATUS_FIFO_OFLOW = 0x10  # Register 58 bit 4
INT_STATUS_DATA_RDY = 0x01  # bit 0
#: Register 58: "Each bit will clear after the register is read." (with INT_PIN_CFG.INT_RD_CLEAR at its reset 0)
INT_STATUS_CLEARED_BY_READ = 0xFF
DLPF_CFG_MASK = 0x07
FS_SEL_SHIFT = 3  # FS_SEL / AFS_SEL: bits 4:3 of GYRO_CONFIG / ACCEL_CONFIG
FS_SEL_MASK = 0x03

# Register 35: the FIFO takes the enabled data registers in register order, each a (bit, first byte,
# end byte) slice of the 14 data bytes.
FIFO_EN_TEMP = 0x80
FIFO_EN_XG = 0x40
FIFO_EN_YG = 0x20
FIFO_EN_ZG = 0x10
FIFO_EN_ACCEL = 0x08
_TEMP, _GYRO = TEMP_OUT_H - ACCEL_XOUT_H, GYRO_XOUT_H - ACCEL_XOUT_H
FIFO_SOURCES = (
    (FIFO_EN_ACCEL, 0, _TEMP),
    (FIFO_EN_TEMP, _TEMP, _GYRO),
    (FIFO_EN_XG, _GYRO, _GYRO + 2),
    (FIFO_EN_YG, _GYRO + 2, _GYRO + 4),
    (FIFO_EN_ZG, _GYRO + 4, _GYRO + 6),
)
FIFO_CAPACITY_BYTES = 1024  # Register 116: overflow drops the oldest bytes and sets FIFO_OFLOW_INT

# Sensitivities (Registers 59-64, 65-66, 67-72), indexed by AFS_SEL / FS_SEL.
STANDARD_GRAVITY_MPS2 = 9.80665  # the g of "LSB/g"
ACCEL_FULL_SCALE_G = (2, 4, 8, 16)
ACCEL_LSB_PER_G = (16384.0, 8192.0, 4096.0, 2048.0)
GYRO_FULL_SCALE_DPS = (250, 500, 1000, 2000)
GYRO_LSB_PER_DPS = (131.0, 65.5, 32.8, 16.4)
TEMP_LSB_PER_C = 340.0  # temperature °C = TEMP_OUT / 340 + 36.53
TEMP_OFFSET_C = 36.53

#: Register 26, DLPF_CFG -> (accel bandwidth Hz, accel delay s, gyro bandwidth Hz, gyro delay s); 7 is
#: reserved (the chip models it as 0).
DLPF = {
    0: (260.0, 0.0, 256.0, 0.00098),
    1: (184.0, 0.0020, 188.0, 0.0019),
    2: (94.0, 0.0030, 98.0, 0.0028),
    3: (44.0, 0.0049, 42.0, 0.0048),
    4: (21.0, 0.0085, 20.0, 0.0083),
    5: (10.0, 0.0138, 10.0, 0.0134),
    6: (5.0, 0.0190, 5.0, 0.0186),
}


def gyro_output_rate_hz(dlpf_cfg: int) -> float:
    """Register 25: the gyro output rate is 8 kHz with the DLPF off (DLPF_CFG 0 or 7), else 1 kHz."""
    return 8000.0 if dlpf_cfg in (0, 7) else 1000.0


def fifo_packet_bytes(fifo_en: int) -> int:
    """Bytes one sample adds to the FIFO under the FIFO_EN value ``fifo_en``."""
    return sum(end - start for bit, start, end in FIFO_SOURCES if fifo_en & bit)
