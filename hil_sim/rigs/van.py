"""The van estimator in lockstep HIL: plant → virtual ECU → ``edge_sim`` CAN → the app → CAN + slot.

:func:`run_van_sim` wires, on one :class:`~hil_sim.clock.SimClock`:

- a :class:`~hil_sim.plants.vehicle.VehiclePlant` (the VAN) driven by a manoeuvre's driver (default:
  seed 000's sine-sweep validation run, :func:`hil_sim.scenarios.van.evaluation_manoeuvres`);
- a :class:`~hil_sim.devices.can_node.VirtualCanNode` (the van's ECU) that encodes the plant's sensor
  signals, with Gaussian sensor noise (the training set's, seeded) into ``VAN_IMU`` and
  ``VAN_CHASSIS`` with the project's DBC and sends them every 20 ms on ``can.Bus(interface="edge_sim")``,
  with faults from a :class:`~hil_sim.faults.FaultSchedule` (frame loss, delay, bus-off);
- the device app, :class:`edge.apps.van_estimator.VanEstimator`, on its own ``edge_sim`` bus object,
  decoding through ``CanSource`` with the same DBC and the shipped van mapping, publishing
  ``VAN_ESTIMATE`` back and writing its SlotWriter.

Each 20 ms cycle it records the plant's truth, the app's decoded features and estimate, the
``VAN_ESTIMATE`` frame as the ECU decodes it off the wire, and the slot as a
:class:`~edge.control.handoff.SlotReader` reads it; RMSE against the truth over the valid cycles and
an optional PNG (true vs estimated roll and sideslip, invalid cycles shaded) come out.

Not modelled: transport latency (a frame carries the plant's state at its send instant, so the app's
input is as fresh as the offline dataset's samples), CAN arbitration and bus load (see
:mod:`hil_sim.devices.can_bus`), sensor dynamics beyond white noise.

Example::

    result = run_van_sim("models/roll_sideslip.edgebundle", plot="van.png")
    result.metrics["roll"]["rmse_deg"], result.app_stats["invalid_cycles"]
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
from hil_sim.rigs.can_rig import CanRig, CanRigResult, frame_loss_faults, load_rig_model, noise_table, noisy_sensors, print_report
from hil_sim.plants.vehicle import VAN, VehiclePlant
from hil_sim.scenarios.dataset import DEFAULT_SENSOR_NOISE
from hil_sim.scenarios.manoeuvres import Manoeuvre
from hil_sim.scenarios.van import angle_error_metrics, evaluation_manoeuvres

ECU_MESSAGES = ("VAN_IMU", "VAN_CHASSIS")
ESTIMATE_MESSAGE = "VAN_ESTIMATE"
WIRE_SIGNALS = ("RollAngle", "SideslipAngle", "EstimateValid")


@dataclass(kw_only=True)
class VanSimResult(CanRigResult):
    """The van rig's run (:class:`~hil_sim.rigs.can_rig.CanRigResult` plus): ``truth``/``estimate``
    (N, 2) rad, roll and sideslip; ``features`` (N, 6) the app's decoded signals
    (``feature_names``); ``model_inputs`` (N, F) the row the model was fed (the signals and their
    window statistics in the bundle's order; NaN when none); ``wire`` (N, 3) ``VAN_ESTIMATE`` (roll,
    sideslip, EstimateValid); ``slot`` (N, 3) roll, sideslip, valid. ``metrics``: RMSE / max / E_t in
    degrees over the valid cycles (:func:`~hil_sim.scenarios.van.angle_error_metrics`).
    """

    manoeuvre: str
    truth: np.ndarray
    estimate: np.ndarray
    features: np.ndarray
    feature_names: tuple[str, ...] = ()
    model_inputs: np.ndarray | None = None

    def _summary_head(self) -> dict[str, Any]:
        return {"manoeuvre": self.manoeuvre}


def run_van_sim(
    bundle: Any = os.path.join("models", "roll_sideslip.edgebundle"),
    manoeuvre: str | Manoeuvre = "sine_sweep_40kmh_mu0.85",
    *,
    duration_s: float | None = None,
    noise: str | Mapping[str, float] | None = "default",
    seed: int = 7,
    faults: FaultSchedule | None = None,
    backend: str = "auto",
    plot: str | os.PathLike | None = None,
    channel: str | None = None,
    can_root: str | None = None,
    at: Sequence[tuple[float, Callable[[Any], Any]]] = (),
    reload_options: Mapping[str, Any] | None = None,
) -> VanSimResult:
    """Run the app against the plant in lockstep (see the module docstring). ``bundle``: a path or a
    loaded ``edge.runtime`` model. ``manoeuvre``: a name from
    :func:`~hil_sim.scenarios.van.evaluation_manoeuvres` or a Manoeuvre of batch 1. ``seed`` seeds the
    sensor noise and the fault draws. ``channel``/``can_root``: the ``edge_sim`` medium (default: a
    fresh channel under the default root). ``bundle`` may be a flash target directory: the app then
    hot-reloads what is flashed there during the run (``reload_options`` for its ModelReloader), and
    ``at`` schedules actions such as a flash: ``(t_s, callable)`` pairs, each called once with the
    app when the simulated time reaches ``t_s`` (the simulated clock stands still while it runs)."""
    from edge.apps.van_estimator import open_van_estimator

    if isinstance(manoeuvre, str):
        m = evaluation_manoeuvres(VAN, [manoeuvre])[manoeuvre]
    else:
        m = manoeuvre
    if m.batch != 1:
        raise EdgeValueError(f"the HIL rig drives one vehicle; manoeuvre {m.name!r} has a batch of {m.batch}")
    clock = SimClock()
    plant = VehiclePlant(m.vehicle, road=m.road, initial_speed_mps=float(np.ravel(m.initial_speed_mps)[0]),
                         driver=m.driver, control_period_s=0.01)
    plant.attach(clock)

    def signals_at(t_s: float) -> dict[str, float]:
        # A frame carries the plant's state at its send instant: step the plant there first (the
        # plant's own ticker at the same instant then has nothing left to do).
        plant.advance_to(t_s)
        return plant.signals(t_s)

    sensors = noisy_sensors(signals_at, noise_table(noise, DEFAULT_SENSOR_NOISE), np.random.default_rng(seed))
    faults = faults if faults is not None else FaultSchedule(seed=seed)
    model, loaded = load_rig_model(bundle, backend, allow_target_dir=True)
    try:
        with CanRig(clock, sensors, messages=ECU_MESSAGES, mapping="van", node_name="van_ecu", channel_prefix="van",
                    faults=faults, channel=channel, can_root=can_root) as rig:
            app = rig.attach(open_van_estimator(model, rig.app_bus, rig.mapping, db=rig.db, clock=clock, backend=backend,
                                                reload_options=dict(reload_options or {})))

            def record(est, tick) -> dict[str, Any]:
                truth = plant.signals(tick.start_s)
                return {"t": est.t_s,
                        "truth": (truth["true_roll_rad"], truth["true_sideslip_rad"]),
                        "est": (est.roll_rad, est.sideslip_rad), "valid": est.valid, "reason": est.reason,
                        "x": est.features, "xin": est.model_input}

            loop_stats, rows = rig.run(m.duration_s if duration_s is None else duration_s, record, ESTIMATE_MESSAGE,
                                       WIRE_SIGNALS, at=at)
            common = rig.result_fields(loop_stats, rows)
            valid = common["valid"]
            truth = np.array(rows["truth"], dtype=np.float64).reshape(-1, 2)
            est = np.array(rows["est"], dtype=np.float64).reshape(-1, 2)
            metrics = angle_error_metrics(est[valid], truth[valid])
            metrics["valid_fraction"] = float(valid.mean()) if len(valid) else 0.0
            result = VanSimResult(
                **common, metrics=metrics, manoeuvre=m.name if isinstance(manoeuvre, Manoeuvre) else manoeuvre,
                truth=truth, estimate=est, features=np.array(rows["x"], dtype=np.float64).reshape(len(valid), -1),
                feature_names=app.feature_names,
                model_inputs=np.array(rows["xin"], dtype=np.float64).reshape(len(valid), -1),
            )
    finally:
        if loaded is not None:
            loaded.close()
    if plot is not None:
        result.plot_path = str(plot_van_sim(result, plot))
    return result


def plot_van_sim(result: VanSimResult, path: str | os.PathLike) -> str:
    """True vs estimated roll and sideslip (degrees) over time; invalid cycles shaded."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, figsize=(10, 6.5), sharex=True)
    t = result.t_s
    for j, (ax, name) in enumerate(zip(axes, ("roll", "sideslip"))):
        est = np.where(result.valid, np.degrees(result.estimate[:, j]), np.nan)
        ax.plot(t, np.degrees(result.truth[:, j]), color="black", lw=1.4, label="plant (truth)")
        ax.plot(t, est, color="tab:orange", lw=1.0, ls="--", label=f"estimate ({result.backend} {result.artifact})")
        invalid = ~result.valid
        if invalid.any():
            ax.fill_between(t, 0, 1, where=invalid, transform=ax.get_xaxis_transform(), color="tab:red", alpha=0.15,
                            step="mid", label="estimate invalid")
        m = result.metrics[name]
        rmse = "-" if m["rmse_deg"] is None else f"{m['rmse_deg']:.3f}°"
        mx = "-" if m["max_abs_deg"] is None else f"{m['max_abs_deg']:.3f}°"
        ax.set_ylabel(f"{name} angle [deg]")
        ax.set_title(f"{name}: RMSE {rmse}, max error {mx} over valid cycles", fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(f"van roll + sideslip estimator, lockstep HIL over edge_sim CAN: {result.manoeuvre}", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


def run_from_args(args: argparse.Namespace) -> int:
    """``edge run van --sim``: run the rig with the CLI's options and print the figures."""
    faults = frame_loss_faults(args.frame_loss, target="VAN_IMU")
    result = run_van_sim(args.bundle, args.manoeuvre, duration_s=args.duration, faults=faults, backend=args.backend,
                         plot=args.plot)

    def lines():
        m, summary = result.metrics, result.summary()
        yield (f"edge run van --sim: {result.manoeuvre}, {summary['cycles']} cycles at 50 Hz, "
               f"{summary['valid_cycles']} valid; {result.backend} {result.artifact}")
        for name in ("roll", "sideslip"):
            if m[name]["rmse_deg"] is not None:
                yield (f"  {name:8s} RMSE {m[name]['rmse_deg']:.4f} deg  max {m[name]['max_abs_deg']:.4f} deg  "
                       f"E_t {m[name]['norm_error']:.4f}")
        yield f"  estimator: {result.app_stats}"

    return print_report(result, args.json, lines)
