"""Device drivers. Each takes its bus or pins (smbus2.SMBus-like, can.BusABC, gpiozero devices, a frame
source); nothing opens hardware at import time. Virtual stand-ins live in ``hil_sim.devices``."""
