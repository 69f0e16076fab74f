"""Physical plants of the HIL simulator: plain numpy, deterministic, fixed-step integrators.

- :mod:`hil_sim.plants.wip_robot` — the wheeled inverted pendulum robot (seed 004), 1 kHz, with
  :mod:`hil_sim.plants.dc_motor` (gear motors, back-EMF, stick-slip friction, the identified G(s)).
- :mod:`hil_sim.plants.vehicle` — double-track vehicle with roll and four wheel speeds, van and
  Formula-Student parameter sets (seeds 000, 001, 003), batched; ``VehiclePlant`` for lockstep HIL.
- :mod:`hil_sim.plants.ev_brake` — EV on a dynamometer with eq. 20 brake hydraulics and regen (seed 002).
- :mod:`hil_sim.plants.quarter_car` — quarter-car tyre load (seed 003).

Each module's docstring gives its equations, parameters with units and sources, and what it leaves out.
"""
