"""Hardware-in-the-loop simulator: plants, virtual devices at the library interfaces, faults, clock.

Virtual devices emulate the wire (I2C registers, CAN frames, GPIO pin states, camera frames) from
a plant's state, so the drivers in ``edge.drivers`` run unmodified against them.
"""
