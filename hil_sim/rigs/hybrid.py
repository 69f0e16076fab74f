"""The hybrid estimator in lockstep HIL: plant → virtual ECU → ``edge_sim`` CAN → the app → CAN + slot.

:func:`run_hybrid_sim` wires, on one :class:`~hil_sim.clock.SimClock`:

- a :class:`~hil_sim.plants.vehicle.VehiclePlant` (the VAN) driven by a held-out manoeuvre of
  :func:`hil_sim.scenarios.hybrid.test_manoeuvres` (default: seed 003's test, the ISO 3888-1 double
  lane change at 90 km/h);
- a :class:`~hil_sim.devices.can_node.VirtualCanNode` (the van's ECU) that encodes the plant's
  sensor signals, with the training set's Gaussian sensor noise (seeded), into ``HYBRID_IMU`` and
  ``HYBRID_CHASSIS`` every 10 ms on ``can.Bus(interface="edge_sim")``, with faults from a
  :class:`~hil_sim.faults.FaultSchedule`, and the plant's true sideslip and yaw rate in
  ``HYBRID_REFERENCE`` (a test vehicle's reference sensors: the mapping's targets, what a recording
  trains the recipe on, ``--from-log``);
- the device app, :class:`edge.apps.hybrid_estimator.HybridEstimator`, on its own ``edge_sim`` bus
  object with the shipped hybrid mapping, publishing ``HYBRID_ESTIMATE`` back and writing its slot.

Each 10 ms cycle it records the plant's truth (sideslip, yaw rate), the app's physics and hybrid
estimates and decoded sensors, the ``HYBRID_ESTIMATE`` frame as the ECU decodes it, and the slot as a
:class:`~edge.control.handoff.SlotReader` reads it. RMSE of the physical models and of the hybrid
against the truth over the valid cycles, and an optional PNG, come out.

Not modelled: as :mod:`hil_sim.rigs.van` (no transport latency, arbitration or bus load; white
sensor noise only).

Example::

    result = run_hybrid_sim("models/hybrid_estimator.edgebundle", plot="hybrid.png")
    result.metrics["yaw_rate"]["hybrid_rmse"], result.app_stats["invalid_cycles"]
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Iterable

import numpy as np

from edge.apps.hybrid_estimator import DEFAULT_BUNDLE, open_hybrid_estimator
from edge.errors import EdgeValueError
from hil_sim.rigs import can_rig
from hil_sim.scenarios.dataset import DEFAULT_SENSOR_NOISE
from hil_sim.scenarios.hybrid import test_manoeuvres
from hil_sim.scenarios.manoeuvres import Manoeuvre
from hil_sim.scenarios.vehicle_family import vehicle_named

if TYPE_CHECKING:
    from typing_extensions import Unpack  # typing's own from Python 3.11

QUANTITIES = ("sideslip", "yaw_rate")


@dataclass(kw_only=True)
class HybridSimResult(can_rig.ManoeuvreResult, can_rig.CascadeResult):
    """The hybrid rig's run (:class:`~hil_sim.rigs.can_rig.ManoeuvreResult` and
    :class:`~hil_sim.rigs.can_rig.CascadeResult` plus): ``truth``, ``estimate`` (hybrid; the held
    value when invalid), ``physics`` (N, 2) sideslip rad / yaw rate rad/s; ``wire`` (N, 3)
    ``HYBRID_ESTIMATE``; ``slot`` (N, 5). ``metrics``: per quantity, RMSE of the physics and of the
    hybrid over the valid cycles."""

    truth: np.ndarray
    estimate: np.ndarray


class HybridRig(can_rig.VehicleRig):
    """The hybrid rig (see the module docstring): ``manoeuvre`` a name of
    :func:`~hil_sim.scenarios.hybrid.test_manoeuvres` or a Manoeuvre of batch 1. No hot reload."""

    messages, reference_messages = ("HYBRID_IMU", "HYBRID_CHASSIS"), ("HYBRID_REFERENCE",)
    mapping, node_name, channel_prefix = "hybrid", "van_ecu", "hybrid"
    answer_message, answer_signals = "HYBRID_ESTIMATE", ("SideslipAngle", "YawRate", "EstimateValid")
    lost_message, default_noise, app_opener = "HYBRID_IMU", DEFAULT_SENSOR_NOISE, staticmethod(open_hybrid_estimator)
    hot_reload = False

    def __init__(self, manoeuvre: str | Manoeuvre = "iso_dlc_90kmh", vehicle: str = "VAN"):
        if isinstance(manoeuvre, str):
            table = test_manoeuvres(vehicle_named(vehicle))   # the plant of the run (default: the VAN)
            if manoeuvre not in table:
                raise EdgeValueError(f"unknown manoeuvre {manoeuvre!r}; the held-out ones are {sorted(table)}")
            super().__init__(table[manoeuvre], manoeuvre)
        else:
            super().__init__(manoeuvre)

    def record(self, est: Any, tick: Any) -> dict[str, Any]:
        truth = self.plant.signals(tick.start_s)
        return {"t": est.t_s, "truth": (truth["true_sideslip_rad"], truth["true_yaw_rate_rads"]),
                "est": (est.sideslip_rad, est.yaw_rate_rads), "pm": (est.sideslip_pm_rad, est.yaw_rate_pm_rads),
                "valid": est.valid, "reason": est.reason, "x": est.sensors}

    def result(self, app: Any, rows: dict[str, list], common: dict[str, Any]) -> HybridSimResult:
        valid = common["valid"]
        truth, est, pm = (can_rig.rows_array(rows, k, 2) for k in ("truth", "est", "pm"))
        metrics: dict[str, Any] = {}
        for j, q in enumerate(QUANTITIES):
            metrics[q] = {"physics_rmse": can_rig.rmse(pm[valid, j], truth[valid, j]),
                          "hybrid_rmse": can_rig.rmse(est[valid, j], truth[valid, j]),
                          "units": "rad" if q == "sideslip" else "rad/s"}
        metrics["valid_fraction"] = can_rig.valid_fraction(valid)
        return HybridSimResult(**common, metrics=metrics, manoeuvre=self.manoeuvre_name, truth=truth, estimate=est,
                               physics=pm, sensors=can_rig.rows_array(rows, "x", -1), physics_resets=app.physics_resets)

    def plot(self, result: HybridSimResult, path: str | os.PathLike) -> str:
        return plot_hybrid_sim(result, path)

    def report_lines(self, result: HybridSimResult) -> Iterable[str]:
        yield can_rig.report_head("hybrid", result.manoeuvre, result, 100)
        for q in QUANTITIES:
            m = result.metrics[q]
            if m["hybrid_rmse"] is not None:
                yield f"  {q:9s} RMSE physics {m['physics_rmse']:.4f}  hybrid {m['hybrid_rmse']:.4f} {m['units']}"
        yield f"  estimator: {result.app_stats}  physics resets: {result.physics_resets}"


def run_hybrid_sim(bundle: Any = DEFAULT_BUNDLE, manoeuvre: str | Manoeuvre = "iso_dlc_90kmh", *,
                   duration_s: float | None = None, **options: Unpack[can_rig.RigOptions]) -> HybridSimResult:
    """Run the app against the plant in lockstep (see the module docstring). ``bundle``: a path or a
    loaded model. ``manoeuvre``: a name of :func:`~hil_sim.scenarios.hybrid.test_manoeuvres` or a
    Manoeuvre of batch 1; ``duration_s`` defaults to its own. ``options`` (noise, seed, faults,
    backend, plot, channel, can_root, at): :meth:`~hil_sim.rigs.can_rig.CanRigSpec.run`'s."""
    return HybridRig(manoeuvre).run(bundle, duration_s=duration_s, **options)


def plot_hybrid_sim(result: HybridSimResult, path: str | os.PathLike) -> str:
    """Truth, physics and hybrid sideslip (deg) and yaw rate (deg/s) over time; invalid cycles shaded."""
    fig, axes = can_rig.pyplot().subplots(2, 1, figsize=(10, 6.5), sharex=True)
    t = result.t_s
    for j, (ax, q, unit) in enumerate(zip(axes, QUANTITIES, ("deg", "deg/s"), strict=True)):
        ax.plot(t, np.degrees(result.truth[:, j]), color="tab:red", lw=1.4, label="plant (truth)")
        ax.plot(t, np.degrees(result.physics[:, j]), color="tab:blue", lw=1.0, label="physical model")
        ax.plot(t, np.where(result.valid, np.degrees(result.estimate[:, j]), np.nan), color="tab:green", lw=1.0,
                ls="--", label=f"hybrid ({result.backend} {result.artifact})")
        can_rig.shade_invalid(ax, t, result.valid)
        m = result.metrics[q]
        ax.set_ylabel(f"{q.replace('_', ' ')} [{unit}]")
        ax.set_title(f"{q.replace('_', ' ')}: RMSE physics {can_rig.or_dash(m['physics_rmse'])}, "
                     f"hybrid {can_rig.or_dash(m['hybrid_rmse'])} "
                     f"{m['units']} over valid cycles", fontsize=10)
    return can_rig.finish_figure(fig, axes, path, title_size=11,
                                 title=f"cascaded hybrid estimator, lockstep HIL over edge_sim CAN: {result.manoeuvre}")


#: ``edge run hybrid --sim``: the rig with the command line's options, its figures printed.
run_from_args = HybridRig.run_from_args
#: ``edge campaign``'s run of ``edge run X --sim`` (the same rig and options, no printing).
simulate_from_args = HybridRig.simulate_from_args
