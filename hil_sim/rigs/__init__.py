"""HIL rigs: an app from ``edge.apps`` wired to a plant through virtual devices, in lockstep.

- :mod:`hil_sim.rigs.van` — the van estimator (``edge van --sim``): VehiclePlant driven by a
  manoeuvre, a virtual ECU on ``edge_sim`` CAN, the app decoding the same DBC.
"""
