"""The hybrid estimator in lockstep HIL: plant → virtual ECU → ``edge_sim`` CAN → the app → CAN + slot.

:func:`run_hybrid_sim` wires, on one :class:`~hil_sim.clock.SimClock`:

- a :class:`~hil_sim.plants.vehicle.VehiclePlant` (the VAN) driven by a held-out manoeuvre of
  :func:`hil_sim.scenarios.hybrid.test_manoeuvres` (default: seed 003's test, the ISO 3888-1 double
  lane change at 90 km/h);
- a :class:`~hil_sim.devices.can_node.VirtualCanNode` (the van's ECU) that encodes the plant's
  sensor signals, with the training set's Gaussian sensor noise (seeded), into ``HYBRID_IMU`` and
  ``HYBRID_CHASSIS`` every 10 ms on ``can.Bus(interface="edge_sim")``, with faults from a
  :class:`~hil_sim.faults.FaultSchedule`;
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

import argparse
import os
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from edge.errors import EdgeValueError
from hil_sim.clock import SimClock
from hil_sim.faults import FaultSchedule
from hil_sim.plants.vehicle import VehiclePlant
from hil_sim.rigs.can_rig import CanRig, CanRigResult, frame_loss_faults, load_rig_model, noise_table, noisy_sensors, print_report
from hil_sim.scenarios.dataset import DEFAULT_SENSOR_NOISE
from hil_sim.scenarios.hybrid import test_manoeuvres
from hil_sim.scenarios.manoeuvres import Manoeuvre

ECU_MESSAGES = ("HYBRID_IMU", "HYBRID_CHASSIS")
ESTIMATE_MESSAGE = "HYBRID_ESTIMATE"
WIRE_SIGNALS = ("SideslipAngle", "YawRate", "EstimateValid")
QUANTITIES = ("sideslip", "yaw_rate")


@dataclass(kw_only=True)
class HybridSimResult(CanRigResult):
    """The hybrid rig's run (:class:`~hil_sim.rigs.can_rig.CanRigResult` plus): ``truth``,
    ``estimate`` (hybrid; the held value when invalid), ``physics`` (N, 2) sideslip rad / yaw rate
    rad/s; ``sensors`` (N, F) the decoded CAN features; ``wire`` (N, 3) ``HYBRID_ESTIMATE``; ``slot``
    (N, 5). ``metrics``: per quantity, RMSE of the physics and of the hybrid over the valid cycles."""

    manoeuvre: str
    truth: np.ndarray
    estimate: np.ndarray
    physics: np.ndarray
    sensors: np.ndarray
    physics_resets: int = 0

    def _summary_head(self) -> dict[str, Any]:
        return {"manoeuvre": self.manoeuvre}

    def _summary_extra(self) -> dict[str, Any]:
        return {"physics_resets": self.physics_resets}


def _rmse(a: np.ndarray, b: np.ndarray) -> float | None:
    return float(np.sqrt(np.mean((a - b) ** 2))) if len(a) else None


def run_hybrid_sim(
    bundle: Any = os.path.join("models", "hybrid_estimator.edgebundle"),
    manoeuvre: str | Manoeuvre = "iso_dlc_90kmh",
    *,
    duration_s: float | None = None,
    noise: Mapping[str, float] | None | str = "default",
    seed: int = 7,
    faults: FaultSchedule | None = None,
    backend: str = "auto",
    plot: str | os.PathLike | None = None,
    channel: str | None = None,
    can_root: str | None = None,
    at: Sequence[tuple[float, Callable[[Any], Any]]] = (),
) -> HybridSimResult:
    """Run the app against the plant in lockstep (see the module docstring). ``bundle``: a path or a
    loaded model. ``manoeuvre``: a name of :func:`~hil_sim.scenarios.hybrid.test_manoeuvres` or a
    Manoeuvre of batch 1. ``seed`` seeds the sensor noise and the fault draws. ``at``: ``(t_s,
    callable)`` pairs, each called once with the app when the simulated time reaches ``t_s`` (as
    :func:`hil_sim.rigs.van.run_van_sim`)."""
    from edge.apps.hybrid_estimator import open_hybrid_estimator

    if isinstance(manoeuvre, str):
        table = test_manoeuvres()
        if manoeuvre not in table:
            raise EdgeValueError(f"unknown manoeuvre {manoeuvre!r}; the held-out ones are {sorted(table)}")
        m = table[manoeuvre]
    else:
        m = manoeuvre
    if m.batch != 1:
        raise EdgeValueError(f"the HIL rig drives one vehicle; manoeuvre {m.name!r} has a batch of {m.batch}")
    noise_std = noise_table(noise, DEFAULT_SENSOR_NOISE)
    clock = SimClock()
    plant = VehiclePlant(m.vehicle, road=m.road, initial_speed_mps=float(np.ravel(m.initial_speed_mps)[0]),
                         driver=m.driver, control_period_s=0.01)
    plant.attach(clock)

    def signals_at(t_s: float) -> dict[str, float]:
        plant.advance_to(t_s)  # a frame carries the plant's state at its send instant
        return plant.signals(t_s)

    sensors = noisy_sensors(signals_at, noise_std, np.random.default_rng(seed))
    faults = faults if faults is not None else FaultSchedule(seed=seed)
    model, loaded = load_rig_model(bundle, backend)
    try:
        with CanRig(clock, sensors, messages=ECU_MESSAGES, mapping="hybrid", node_name="van_ecu",
                    channel_prefix="hybrid", faults=faults, channel=channel, can_root=can_root) as rig:
            app = rig.attach(open_hybrid_estimator(model, rig.app_bus, rig.mapping, db=rig.db, clock=clock))

            def record(est, tick) -> dict[str, Any]:
                truth = plant.signals(tick.start_s)
                return {"t": est.t_s, "truth": (truth["true_sideslip_rad"], truth["true_yaw_rate_rads"]),
                        "est": (est.sideslip_rad, est.yaw_rate_rads), "pm": (est.sideslip_pm_rad, est.yaw_rate_pm_rads),
                        "valid": est.valid, "reason": est.reason, "x": est.sensors}

            loop_stats, rows = rig.run(m.duration_s if duration_s is None else duration_s, record, ESTIMATE_MESSAGE,
                                       WIRE_SIGNALS, at=at)
            common = rig.result_fields(loop_stats, rows)
            valid = common["valid"]
            truth = np.array(rows["truth"], dtype=np.float64).reshape(-1, 2)
            est = np.array(rows["est"], dtype=np.float64).reshape(-1, 2)
            pm = np.array(rows["pm"], dtype=np.float64).reshape(-1, 2)
            metrics: dict[str, Any] = {}
            for j, q in enumerate(QUANTITIES):
                metrics[q] = {"physics_rmse": _rmse(pm[valid, j], truth[valid, j]),
                              "hybrid_rmse": _rmse(est[valid, j], truth[valid, j]),
                              "units": "rad" if q == "sideslip" else "rad/s"}
            metrics["valid_fraction"] = float(valid.mean()) if len(valid) else 0.0
            result = HybridSimResult(
                **common, metrics=metrics, manoeuvre=m.name if isinstance(manoeuvre, Manoeuvre) else manoeuvre,
                truth=truth, estimate=est, physics=pm, sensors=np.array(rows["x"], dtype=np.float64).reshape(len(valid), -1),
                physics_resets=app.physics_resets,
            )
    finally:
        if loaded is not None:
            loaded.close()
    if plot is not None:
        result.plot_path = str(plot_hybrid_sim(result, plot))
    return result


def plot_hybrid_sim(result: HybridSimResult, path: str | os.PathLike) -> str:
    """Truth, physics and hybrid sideslip (deg) and yaw rate (deg/s) over time; invalid cycles shaded."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, figsize=(10, 6.5), sharex=True)
    t = result.t_s
    for j, (ax, q, unit) in enumerate(zip(axes, QUANTITIES, ("deg", "deg/s"))):
        ax.plot(t, np.degrees(result.truth[:, j]), color="tab:red", lw=1.4, label="plant (truth)")
        ax.plot(t, np.degrees(result.physics[:, j]), color="tab:blue", lw=1.0, label="physical model")
        ax.plot(t, np.where(result.valid, np.degrees(result.estimate[:, j]), np.nan), color="tab:green", lw=1.0,
                ls="--", label=f"hybrid ({result.backend} {result.artifact})")
        if (~result.valid).any():
            ax.fill_between(t, 0, 1, where=~result.valid, transform=ax.get_xaxis_transform(), color="grey", alpha=0.15,
                            step="mid", label="estimate invalid")
        m = result.metrics[q]
        fmt = lambda v: "-" if v is None else f"{v:.4f}"
        ax.set_ylabel(f"{q.replace('_', ' ')} [{unit}]")
        ax.set_title(f"{q.replace('_', ' ')}: RMSE physics {fmt(m['physics_rmse'])}, hybrid {fmt(m['hybrid_rmse'])} "
                     f"{m['units']} over valid cycles", fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(f"cascaded hybrid estimator, lockstep HIL over edge_sim CAN: {result.manoeuvre}", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


def run_from_args(args: argparse.Namespace) -> int:
    """``edge run hybrid --sim``: run the rig with the CLI's options and print the figures."""
    faults = frame_loss_faults(args.frame_loss, target="HYBRID_IMU")
    result = run_hybrid_sim(args.bundle, args.manoeuvre, duration_s=args.duration, faults=faults, backend=args.backend,
                            plot=args.plot)
    def lines():
        summary = result.summary()
        yield (f"edge run hybrid --sim: {result.manoeuvre}, {summary['cycles']} cycles at 100 Hz, "
               f"{summary['valid_cycles']} valid; {result.backend} {result.artifact}")
        for q in QUANTITIES:
            m = result.metrics[q]
            if m["hybrid_rmse"] is not None:
                yield f"  {q:9s} RMSE physics {m['physics_rmse']:.4f}  hybrid {m['hybrid_rmse']:.4f} {m['units']}"
        yield f"  estimator: {result.app_stats}  physics resets: {result.physics_resets}"

    return print_report(result, args.json, lines)
