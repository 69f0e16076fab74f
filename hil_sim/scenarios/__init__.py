"""Driver inputs over time that exercise the plants, and the runners that turn them into datasets.

- :mod:`hil_sim.scenarios.manoeuvres` — the seeds' manoeuvre grids (double lane change, J-turn,
  sine steer, slalom, constant radius, random steer) and the Formula-Student traction-loss events.
- :mod:`hil_sim.scenarios.drivers` — path/circle followers, open-loop steering, speed hold, pedals.
- :mod:`hil_sim.scenarios.dataset` — :func:`run_manoeuvre` → columnar dataset, ``.npz`` I/O.
- :mod:`hil_sim.scenarios.labels` — seed 001's slip-hysteresis traction-loss labels.
- :mod:`hil_sim.scenarios.traction` — seed 001's dataset: event grids, held-out grid, 29 features, windows, TTD.
- :mod:`hil_sim.scenarios.ev_cycles` — random urban braking cycles for the EV (seed 002).
- :mod:`hil_sim.scenarios.bumps` — speed-bump tracks for the quarter car (seed 003).
- :mod:`hil_sim.scenarios.vehicle_family` — families of road vehicles (seeded draws), held-out vehicles
  outside them and the leave-one-vehicle-out split, for training and testing across vehicles (issue 16).
"""
