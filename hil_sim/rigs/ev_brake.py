"""The EV brake-pressure estimator in lockstep HIL: EV on the dyno → virtual ECU → ``edge_sim`` CAN → the app → CAN + slot.

:func:`run_ev_brake_sim` wires, on one :class:`~hil_sim.clock.SimClock`:

- an :class:`EvDynoPlant`: :class:`~hil_sim.plants.ev_brake.EvOnDyno` (batch 1) stepped every 5 ms
  by the cycles' driver (:class:`~hil_sim.scenarios.ev_cycles.CycleDriver`) along one random urban
  cycle (:func:`~hil_sim.scenarios.ev_cycles.random_speed_profiles`); by default the recipe's first
  held-out cycle (seed 1011, its initial state of charge), which training never saw;
- a :class:`~hil_sim.devices.can_node.VirtualCanNode` (the EV's ECU) that encodes the powertrain
  signals with Gaussian sensor noise (the training set's, seeded) into ``EV_DRIVE`` and
  ``EV_BATTERY`` every 10 ms on ``can.Bus(interface="edge_sim")``, with faults from a
  :class:`~hil_sim.faults.FaultSchedule` (frame loss, delay, bus-off);
- the device app, :class:`edge.apps.brake_estimator.BrakeEstimator`, on its own ``edge_sim`` bus
  object, decoding through ``CanSource`` with the same DBC and the shipped ``ev_dyno`` mapping,
  publishing ``EV_BRAKE_ESTIMATE`` back and writing its SlotWriter.

Each 10 ms cycle it records the plant's true wheel-cylinder pressure, the app's decoded signals and
estimate, the ``EV_BRAKE_ESTIMATE`` frame as the ECU decodes it off the wire and the slot as a
:class:`~edge.control.handoff.SlotReader` reads it; RMSE and R² over the valid cycles and an
optional PNG come out.

Not modelled: transport latency (a frame carries the plant's state at its send instant), CAN
arbitration and bus load, sensor dynamics beyond white noise.

Example::

    result = run_ev_brake_sim("models/brake_pressure.edgebundle", duration_s=60.0, plot="ev_brake.png")
    result.metrics["rmse_mpa"], result.app_stats["invalid_cycles"]
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Iterable

import numpy as np

from edge.apps.brake_estimator import DEFAULT_BUNDLE, open_brake_estimator
from hil_sim.plants.ev_brake import EvOnDyno, EvParams
from hil_sim.rigs import can_rig
from hil_sim.scenarios.ev_cycles import DEFAULT_EV_NOISE, CycleDriver, random_speed_profiles

if TYPE_CHECKING:
    from typing_extensions import Unpack  # typing's own from Python 3.11

#: The recipe's held-out cycles (export.recipes.brake_pressure.RecipeConfig.eval_seed / soc_eval).
HELD_OUT_SEED = 1011
HELD_OUT_SOC = (0.3, 0.95)


class EvDynoPlant:
    """One EV on the dyno following one random cycle; steps every ``dt_s`` on a SimClock.

    :meth:`signals` answers in the ``ev_dyno`` mapping's names and units (speed in m/s, as on the
    wire) plus the truth ``true_brake_pressure_mpa``. The initial state of charge is drawn as
    :func:`~hil_sim.scenarios.ev_cycles.run_ev_cycles` draws it for a (low, high) range, so the
    recipe's held-out run 0 and this plant with the same seed drive the same cycle.

    Example::

        plant = EvDynoPlant(seed=1011, duration_s=60.0); plant.attach(clock)
        clock.sleep(1.0); plant.signals()["vehicle_speed_mps"]
    """

    def __init__(self, seed: int = HELD_OUT_SEED, duration_s: float = 120.0, *,
                 soc0: float | tuple[float, float] = HELD_OUT_SOC, params: EvParams | None = None, dt_s: float = 0.005):
        self.dt_s = float(dt_s)
        target, accel = random_speed_profiles(1, duration_s, self.dt_s, seed)
        if isinstance(soc0, tuple):
            soc0 = float(np.random.default_rng(seed + 2).uniform(*soc0, 1)[0])
        self.soc0 = float(soc0)
        self.ev = EvOnDyno(params, batch=1, soc0=self.soc0)
        self.driver = CycleDriver(target, accel, self.dt_s, self.ev.params)
        self._k = 0

    def attach(self, clock: Any) -> int:
        return clock.add_ticker(self.dt_s, self.advance_to)

    def advance_to(self, t_s: float) -> None:
        """Step the plant (driver, then integration) until its time reaches ``t_s``."""
        while self._k * self.dt_s < float(t_s) - 1e-9:
            self.driver.apply(self.ev, self._k)
            self.ev.step(self.dt_s)
            self._k += 1

    def signals(self, t_s: float | None = None) -> dict[str, float]:
        if t_s is not None:
            self.advance_to(t_s)
        s = self.ev.signals()
        return {
            "vehicle_speed_mps": float(s["vehicle_speed_kmh"][0]) / 3.6,
            "motor_speed_rpm": float(s["motor_speed_rpm"][0]),
            "motor_torque_nm": float(s["motor_torque_nm"][0]),
            "battery_voltage_v": float(s["battery_voltage_v"][0]),
            "battery_current_a": float(s["battery_current_a"][0]),
            "soc_pct": float(s["soc_pct"][0]),
            "true_brake_pressure_mpa": float(s["true_brake_pressure_mpa"][0]),
            "true_brake_pedal": float(s["true_brake_pedal"][0]),
        }


#: Sensor noise in the mapping's names (the training set's DEFAULT_EV_NOISE; speed converted to m/s).
RIG_NOISE = {("vehicle_speed_mps" if k == "vehicle_speed_kmh" else k): (v / 3.6 if k == "vehicle_speed_kmh" else v)
             for k, v in DEFAULT_EV_NOISE.items()}


@dataclass(kw_only=True)
class EvBrakeSimResult(can_rig.CanRigResult):
    """The EV brake rig's run (:class:`~hil_sim.rigs.can_rig.CanRigResult` plus): ``seed`` the
    cycle's; ``truth``/``estimate`` (N,) MPa; ``signals`` (N, 6) the app's decoded raw inputs
    (``signal_names``); ``wire`` (N, 2) ``EV_BRAKE_ESTIMATE`` (pressure, EstimateValid); ``slot`` (N, 2).
    ``metrics``: RMSE / R² / max over the valid cycles."""

    seed: int
    truth: np.ndarray
    estimate: np.ndarray
    signals: np.ndarray
    signal_names: tuple[str, ...] = ()

    def _summary_head(self) -> dict[str, Any]:
        return {"cycle_seed": self.seed}


def pressure_metrics(estimate: np.ndarray, truth: np.ndarray) -> dict[str, Any]:
    """RMSE, max |error| (MPa) and R² over the given samples (None when there are none)."""
    if len(truth) == 0:
        return {"rmse_mpa": None, "max_abs_mpa": None, "r2": None, "samples": 0}
    err = np.asarray(estimate, np.float64) - np.asarray(truth, np.float64)
    ss_tot = float(np.sum((truth - np.mean(truth)) ** 2))
    return {"rmse_mpa": float(np.sqrt(np.mean(err**2))), "max_abs_mpa": float(np.max(np.abs(err))),
            "r2": float(1 - np.sum(err**2) / ss_tot) if ss_tot > 0 else None, "samples": int(len(truth))}


class EvBrakeRig(can_rig.CanRigSpec):
    """The EV brake rig (see the module docstring): the EV on the dyno along cycle ``cycle_seed`` for
    ``duration_s``, from ``soc0``; ``step_hook(app, plant, t_s)`` called before each app cycle."""

    messages, mapping, node_name, channel_prefix = ("EV_DRIVE", "EV_BATTERY", "DYNO_BRAKE_MEAS"), "ev_dyno", "ev_ecu", "evb"
    answer_message, answer_signals = "EV_BRAKE_ESTIMATE", ("BrakePressure", "EstimateValid")
    lost_message, default_noise, app_opener = "EV_DRIVE", RIG_NOISE, staticmethod(open_brake_estimator)

    def __init__(self, cycle_seed: int = HELD_OUT_SEED, duration_s: float = 120.0, *,
                 soc0: float | tuple[float, float] = HELD_OUT_SOC, step_hook: Any = None):
        self.cycle_seed, self.duration_s = cycle_seed, duration_s
        self.plant = EvDynoPlant(cycle_seed, duration_s, soc0=soc0)
        if step_hook is not None:
            self.before_step = lambda app, t_s: step_hook(app, self.plant, t_s)

    def attach(self, clock: Any) -> None:
        self.plant.attach(clock)

    def signals_at(self, t_s: float) -> dict[str, float]:
        # DYNO_BRAKE_MEAS carries the rig's measured pressure (the mapping's target): the truth of a
        # replay and the target of a recipe trained from a recording.
        s = self.plant.signals(t_s)
        s["brake_pressure_mpa"] = s["true_brake_pressure_mpa"]
        return s

    def record(self, est: Any, tick: Any) -> dict[str, Any]:
        return {"t": est.t_s, "truth": self.plant.signals(tick.start_s)["true_brake_pressure_mpa"],
                "est": est.pressure_mpa, "valid": est.valid, "reason": est.reason, "x": est.signals}

    def result(self, app: Any, rows: dict[str, list], common: dict[str, Any]) -> EvBrakeSimResult:
        valid = common["valid"]
        truth, est = can_rig.rows_array(rows, "truth"), can_rig.rows_array(rows, "est")
        metrics = pressure_metrics(est[valid], truth[valid])
        metrics["valid_fraction"] = can_rig.valid_fraction(valid)
        return EvBrakeSimResult(**common, metrics=metrics, seed=self.cycle_seed, truth=truth, estimate=est,
                                signals=can_rig.rows_array(rows, "x", -1), signal_names=app.signal_names)

    def plot(self, result: EvBrakeSimResult, path: str | os.PathLike) -> str:
        return plot_ev_brake_sim(result, path)

    def report_lines(self, result: EvBrakeSimResult) -> Iterable[str]:
        m = result.metrics
        yield can_rig.report_head("ev-brake", f"cycle seed {result.seed}", result, 100)
        if m["rmse_mpa"] is not None:
            yield f"  brake pressure RMSE {m['rmse_mpa']:.4f} MPa  R² {m['r2']:.4f}  max {m['max_abs_mpa']:.3f} MPa"
        yield f"  estimator: {result.app_stats}"

    @classmethod
    def from_args(cls, args: Any) -> "EvBrakeRig":
        return cls(HELD_OUT_SEED if args.cycle_seed is None else args.cycle_seed,
                   120.0 if args.duration is None else args.duration)


def run_ev_brake_sim(bundle: Any = DEFAULT_BUNDLE, *, cycle_seed: int = HELD_OUT_SEED, duration_s: float = 120.0,
                     step_hook: Any = None, soc0: float | tuple[float, float] = HELD_OUT_SOC,
                     **options: Unpack[can_rig.RigOptions]) -> EvBrakeSimResult:
    """Run the app against the plant in lockstep (see the module docstring). ``bundle``: a path, a
    loaded ``edge.runtime`` model or a flash target directory (hot reload). ``soc0``: the battery's
    initial charge (0..1) or the range it is drawn from as the recipe's held-out cycles.
    ``step_hook(app, plant, t_s)``: called before each app cycle (tests inject faults with it).
    ``options`` (noise, seed, faults, backend, plot, channel, can_root, at, reload_options):
    :meth:`~hil_sim.rigs.can_rig.CanRigSpec.run`'s."""
    return EvBrakeRig(cycle_seed, duration_s, soc0=soc0, step_hook=step_hook).run(bundle, **options)


def plot_ev_brake_sim(result: EvBrakeSimResult, path: str | os.PathLike) -> str:
    """True vs estimated wheel-cylinder pressure and vehicle speed over time; invalid cycles shaded."""
    fig, (ax, ax_v) = can_rig.pyplot().subplots(2, 1, figsize=(11, 6), sharex=True,
                                                gridspec_kw={"height_ratios": [2, 1]})
    t = result.t_s
    ax.plot(t, result.truth, color="black", lw=1.3, label="plant wheel-cylinder pressure (truth)")
    ax.plot(t, np.where(result.valid, result.estimate, np.nan), color="tab:orange", lw=1.0, ls="--",
            label=f"estimate ({result.backend} {result.artifact})")
    for a in (ax, ax_v):
        can_rig.shade_invalid(a, t, result.valid, color="tab:red", label="estimate invalid" if a is ax else None)
    m = result.metrics
    title = "no valid cycles" if m["rmse_mpa"] is None else \
        f"RMSE {m['rmse_mpa']:.4f} MPa, R² {m['r2']:.4f}, max error {m['max_abs_mpa']:.3f} MPa over valid cycles"
    ax.set_title(title, fontsize=10)
    ax.set_ylabel("brake pressure [MPa]")
    speed = result.signals[:, list(result.signal_names).index("vehicle_speed_mps")] * 3.6
    ax_v.plot(t, speed, color="tab:blue", lw=1.0)
    ax_v.set_ylabel("speed (CAN) [km/h]")
    return can_rig.finish_figure(fig, (ax, ax_v), path, title_size=11,
                                 title=f"EV brake-pressure estimator, lockstep HIL over edge_sim CAN: cycle seed {result.seed}")


#: ``edge run ev-brake --sim``: the rig with the command line's options, its figures printed.
run_from_args = EvBrakeRig.run_from_args
#: ``edge campaign``'s run of ``edge run X --sim`` (the same rig and options, no printing).
simulate_from_args = EvBrakeRig.simulate_from_args
