"""The van estimator in lockstep HIL: plant → virtual ECU → ``edge_sim`` CAN → the app → CAN + slot.

:func:`run_van_sim` wires, on one :class:`~hil_sim.clock.SimClock`:

- a :class:`~hil_sim.plants.vehicle.VehiclePlant` (the VAN) driven by a manoeuvre's driver (default:
  seed 000's sine-sweep validation run, :func:`hil_sim.scenarios.van.evaluation_manoeuvres`);
- a :class:`~hil_sim.devices.can_node.VirtualCanNode` (the van's ECU) that encodes the plant's sensor
  signals, with Gaussian sensor noise (the training set's, seeded) into ``VAN_IMU`` and
  ``VAN_CHASSIS`` with the project's DBC and sends them every 20 ms, with the true roll and sideslip
  in ``VAN_REFERENCE`` (a test vehicle's reference sensors: the mapping's targets, what a recording
  trains on and a replay compares with), on ``can.Bus(interface="edge_sim")``,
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

import os
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Iterable

import numpy as np

from edge.apps.van_estimator import DEFAULT_BUNDLE, open_van_estimator
from hil_sim.rigs import can_rig
from hil_sim.scenarios.dataset import DEFAULT_SENSOR_NOISE
from hil_sim.scenarios.manoeuvres import Manoeuvre
from hil_sim.scenarios.van import angle_error_metrics, evaluation_manoeuvres
from hil_sim.scenarios.vehicle_family import vehicle_named

if TYPE_CHECKING:
    from typing_extensions import Unpack  # typing's own from Python 3.11

@dataclass(kw_only=True)
class VanSimResult(can_rig.ManoeuvreResult):
    """The van rig's run (:class:`~hil_sim.rigs.can_rig.ManoeuvreResult` plus): ``truth``/``estimate``
    (N, 2) rad, roll and sideslip; ``features`` (N, 6) the app's decoded signals
    (``feature_names``); ``model_inputs`` (N, F) the row the model was fed (the signals and their
    window statistics in the bundle's order; NaN when none); ``wire`` (N, 4) ``VAN_ESTIMATE`` (roll,
    sideslip, EstimateValid, SideslipSource); ``slot`` (N, 4) roll, sideslip, sideslip_source, valid;
    ``sideslip_source`` (N,) the estimate record's (0 the network, 1 the Kalman filter). ``metrics``: RMSE / max / E_t in
    degrees over the valid cycles (:func:`~hil_sim.scenarios.van.angle_error_metrics`).
    """

    truth: np.ndarray
    estimate: np.ndarray
    features: np.ndarray
    feature_names: tuple[str, ...] = ()
    model_inputs: np.ndarray | None = None
    sideslip_source: np.ndarray | None = None


class VanRig(can_rig.VehicleRig):
    """The van rig (see the module docstring): ``manoeuvre`` a name from
    :func:`~hil_sim.scenarios.van.evaluation_manoeuvres` or a Manoeuvre of batch 1."""

    messages, reference_messages = ("VAN_IMU", "VAN_CHASSIS"), ("VAN_REFERENCE",)
    mapping, node_name, channel_prefix = "van", "van_ecu", "van"
    answer_message, answer_signals = "VAN_ESTIMATE", ("RollAngle", "SideslipAngle", "EstimateValid",
                                                      "SideslipSource")
    lost_message, default_noise, app_opener = "VAN_IMU", DEFAULT_SENSOR_NOISE, staticmethod(open_van_estimator)

    def __init__(self, manoeuvre: str | Manoeuvre = "sine_sweep_40kmh_mu0.85", vehicle: str = "VAN",
                 sideslip_fallback: bool | None = None):
        self.sideslip_fallback = sideslip_fallback  # the app's option (None: on for a bundle with the baselines)
        if isinstance(manoeuvre, str):
            # ``vehicle``: the plant driving the named manoeuvre (vehicle_family.vehicle_named: the VAN, a
            # held-out vehicle or a family draw); the app still runs the bundle trained for the VAN.
            super().__init__(evaluation_manoeuvres(vehicle_named(vehicle), [manoeuvre])[manoeuvre], manoeuvre)
        else:
            super().__init__(manoeuvre)

    def open_app(self, model: Any, rig: Any, *, backend: str, reload_options: dict[str, Any]) -> Any:
        reload = {"backend": backend, "reload_options": reload_options} if self.hot_reload else {}
        return self.app_opener(model, rig.app_bus, rig.mapping, db=rig.db, clock=rig.clock,
                               sideslip_fallback=self.sideslip_fallback, **reload)

    def signals_at(self, t_s: float) -> dict[str, float]:
        # VAN_REFERENCE carries the truth as a test vehicle's reference sensors would (the mapping's targets).
        s = super().signals_at(t_s)
        s["roll_rad"], s["sideslip_rad"] = s["true_roll_rad"], s["true_sideslip_rad"]
        return s

    def record(self, est: Any, tick: Any) -> dict[str, Any]:
        truth = self.plant.signals(tick.start_s)
        return {"t": est.t_s, "truth": (truth["true_roll_rad"], truth["true_sideslip_rad"]),
                "est": (est.roll_rad, est.sideslip_rad), "valid": est.valid, "reason": est.reason,
                "x": est.features, "xin": est.model_input, "src": est.sideslip_source}

    def result(self, app: Any, rows: dict[str, list], common: dict[str, Any]) -> VanSimResult:
        valid = common["valid"]
        truth, est = can_rig.rows_array(rows, "truth", 2), can_rig.rows_array(rows, "est", 2)
        metrics = angle_error_metrics(est[valid], truth[valid])
        metrics["valid_fraction"] = can_rig.valid_fraction(valid)
        return VanSimResult(**common, metrics=metrics, manoeuvre=self.manoeuvre_name, truth=truth, estimate=est,
                            features=can_rig.rows_array(rows, "x", -1), feature_names=app.feature_names,
                            model_inputs=can_rig.rows_array(rows, "xin", -1),
                            sideslip_source=can_rig.rows_array(rows, "src", dtype=int))

    def plot(self, result: VanSimResult, path: str | os.PathLike) -> str:
        return plot_van_sim(result, path)

    def report_lines(self, result: VanSimResult) -> Iterable[str]:
        m = result.metrics
        yield can_rig.report_head("van", result.manoeuvre, result, 50)
        for name in ("roll", "sideslip"):
            if m[name]["rmse_deg"] is not None:
                yield (f"  {name:8s} RMSE {m[name]['rmse_deg']:.4f} deg  max {m[name]['max_abs_deg']:.4f} deg  "
                       f"E_t {m[name]['norm_error']:.4f}")
        yield f"  estimator: {result.app_stats}"

    @classmethod
    def from_args(cls, args: Any) -> "VanRig":
        """VehicleRig's options plus the app's ``--no-sideslip-fallback``."""
        return cls(args.manoeuvre, vehicle=args.vehicle, sideslip_fallback=getattr(args, "sideslip_fallback", None))


def run_van_sim(bundle: Any = DEFAULT_BUNDLE, manoeuvre: str | Manoeuvre = "sine_sweep_40kmh_mu0.85", *,
                duration_s: float | None = None, sideslip_fallback: bool | None = None,
                **options: Unpack[can_rig.RigOptions]) -> VanSimResult:
    """Run the app against the plant in lockstep (see the module docstring). ``bundle``: a path, a
    loaded ``edge.runtime`` model or a flash target directory (hot reload). ``manoeuvre``: a name from
    :func:`~hil_sim.scenarios.van.evaluation_manoeuvres` or a Manoeuvre of batch 1; ``duration_s``
    defaults to its own. ``options`` (noise, seed, faults, backend, plot, channel, can_root, at,
    reload_options): :meth:`~hil_sim.rigs.can_rig.CanRigSpec.run`'s; ``sideslip_fallback`` the app's."""
    return VanRig(manoeuvre, sideslip_fallback=sideslip_fallback).run(bundle, duration_s=duration_s, **options)


def plot_van_sim(result: VanSimResult, path: str | os.PathLike) -> str:
    """True vs estimated roll and sideslip (degrees) over time; invalid cycles shaded."""
    fig, axes = can_rig.pyplot().subplots(2, 1, figsize=(10, 6.5), sharex=True)
    t = result.t_s
    for j, (ax, name) in enumerate(zip(axes, ("roll", "sideslip"), strict=True)):
        est = np.where(result.valid, np.degrees(result.estimate[:, j]), np.nan)
        ax.plot(t, np.degrees(result.truth[:, j]), color="black", lw=1.4, label="plant (truth)")
        ax.plot(t, est, color="tab:orange", lw=1.0, ls="--", label=f"estimate ({result.backend} {result.artifact})")
        can_rig.shade_invalid(ax, t, result.valid, color="tab:red")
        m = result.metrics[name]
        ax.set_ylabel(f"{name} angle [deg]")
        ax.set_title(f"{name}: RMSE {can_rig.or_dash(m['rmse_deg'], '.3f', '°')}, max error "
                     f"{can_rig.or_dash(m['max_abs_deg'], '.3f', '°')} over valid cycles", fontsize=10)
    return can_rig.finish_figure(fig, axes, path, title_size=11,
                                 title=f"van roll + sideslip estimator, lockstep HIL over edge_sim CAN: {result.manoeuvre}")


#: ``edge run van --sim``: the rig with the command line's options, its figures printed.
run_from_args = VanRig.run_from_args
#: ``edge campaign``'s run of ``edge run X --sim`` (the same rig and options, no printing).
simulate_from_args = VanRig.simulate_from_args
