"""Rigs: a plant, its virtual devices and an app from ``edge.apps``, wired together for a closed-loop run.

A rig is the HIL's half of ``edge run APP --sim``: it builds the plant and the virtual devices, hands
them to the app's roles exactly as a device would hand them real ones, runs the loop (lockstep on a
:class:`hil_sim.clock.SimClock`, or in real time across processes) and reports against the plant's truth.

- :mod:`hil_sim.rigs.balancer` — the camera-balanced two-wheeled robot (``edge run balancer --sim``).
- :mod:`hil_sim.rigs.van` — the van estimator (``edge run van --sim``): VehiclePlant driven by a
  manoeuvre, a virtual ECU on ``edge_sim`` CAN, the app decoding the same DBC.
- :mod:`hil_sim.rigs.traction` — the traction-loss detector (``edge run traction --sim``): the FS car
  through one held-out event, live slip-hysteresis truth, the app answering ``FS_TRACTION_STATE``.
- :mod:`hil_sim.rigs.ev_brake` — the EV brake-pressure estimator (``edge run ev-brake --sim``).
- :mod:`hil_sim.rigs.hybrid` — the cascaded hybrid estimator (``edge run hybrid --sim``).
- :mod:`hil_sim.rigs.tyre_load` — the hybrid tyre-load estimator (``edge run tyre-load --sim``): the
  quarter car over a bump track, a corner ECU on ``edge_sim`` CAN.
- :mod:`hil_sim.rigs.can_rig` — what the five CAN rigs share: the ``edge_sim`` medium, the virtual
  ECU and the app closed in order, the per-cycle recording, sensor noise, ``--frame-loss`` parsing.
"""
