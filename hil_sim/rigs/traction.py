"""The traction-loss detector in lockstep HIL: FS plant → virtual ECU → ``edge_sim`` CAN → the app → CAN + slot.

:func:`run_traction_sim` wires, on one :class:`~hil_sim.clock.SimClock`:

- a :class:`~hil_sim.plants.vehicle.VehiclePlant` (FORMULA_STUDENT) driven through one of seed 001's
  events (:data:`SIM_SCENARIOS`: conditions of the recipe's held-out grid, never trained on);
- a :class:`~hil_sim.devices.can_node.VirtualCanNode` (the car's ECU) encoding the plant's sensor
  signals with seeded Gaussian noise (the training set's :data:`~hil_sim.scenarios.dataset.DEFAULT_SENSOR_NOISE`)
  into ``FS_WHEEL_SPEEDS``, ``FS_IMU_ACCEL``, ``FS_IMU_GYRO`` (10 ms) and ``FS_POWERTRAIN`` (20 ms),
  with faults from a :class:`~hil_sim.faults.FaultSchedule`;
- the device app :class:`edge.apps.traction_detector.TractionDetector` on its own ``edge_sim`` bus,
  decoding with the same DBC and the shipped ``formula_student`` mapping, answering ``FS_TRACTION_STATE``.

Each 50 ms cycle it records the plant's truth label (seed 001's slip hysteresis run live on the
plant's true slips, :class:`~hil_sim.scenarios.labels.SlipHysteresisLabeller`), the app's raw inputs,
state, probabilities and per-window class, the ``FS_TRACTION_STATE`` frame as the ECU decodes it and
the slot as a :class:`~edge.control.handoff.SlotReader` reads it; figures over the valid cycles and
an optional PNG come out.

Not modelled: transport latency, arbitration and bus load (see :mod:`hil_sim.devices.can_bus`),
sensor dynamics beyond white noise, the CAN signals' quantisation beyond the DBC's scaling.

Example::

    result = run_traction_sim("models/traction_stage1.edgebundle", "lockup", plot="lockup.png")
    result.metrics["state_accuracy"], result.metrics["time_to_detect_s"]
"""

from __future__ import annotations

import argparse
import os
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from edge.apps.traction_features import CLASSES
from edge.errors import EdgeValueError
from hil_sim.clock import SimClock
from hil_sim.faults import FaultSchedule
from hil_sim.plants.vehicle import WHEELS, VehiclePlant
from hil_sim.rigs.can_rig import CanRig, CanRigResult, frame_loss_faults, noise_table, noisy_sensors, print_report
from hil_sim.scenarios.dataset import DEFAULT_SENSOR_NOISE
from hil_sim.scenarios.labels import SlipHysteresisLabeller
from hil_sim.scenarios.manoeuvres import TRACTION_SCENARIOS, Manoeuvre
from hil_sim.scenarios.traction import time_to_detect

ECU_MESSAGES = ("FS_WHEEL_SPEEDS", "FS_IMU_ACCEL", "FS_IMU_GYRO", "FS_POWERTRAIN")
STATE_MESSAGE = "FS_TRACTION_STATE"
WIRE_SIGNALS = ("State", "StateValid", "ProbGrip", "ProbStandstill", "ProbLockup", "ProbPowerover", "ProbLiftoff",
                "ProbUndersteer", "AliveCounter")
#: One run per event, at held-out conditions (:data:`hil_sim.scenarios.traction.HELD_OUT_GRID`).
SIM_SCENARIOS: dict[str, dict[str, Any]] = {
    "standstill": {"throttle": [0.75], "mu": [0.6]},
    "lockup": {"speeds_kmh": [78], "brake": [0.9], "mu": [0.6]},
    "powerover": {"mu": [0.6], "throttle": [0.9]},
    "liftoff": {"mu": [0.6], "corner_fraction": [0.93]},
    "understeer": {"mu": [0.6], "overspeed": [1.7]},
}


@dataclass(kw_only=True)
class TractionSimResult(CanRigResult):
    """The traction rig's run (:class:`~hil_sim.rigs.can_rig.CanRigResult` plus): ``scenario`` and
    its ``conditions``; ``two_stage``; ``truth`` (N,) class ids from the plant's slips;
    ``max_slip_mps`` (N,); ``state`` (N,) the app's state codes (0 UNKNOWN, 1 + class id otherwise);
    ``probabilities`` (N, 6) (NaN when invalid); ``raw_class`` (N,) the model's per-window decision
    (-1 when not run); ``raw`` (N, 12) the app's decoded raw channels; ``wire`` (N, 9) the
    FS_TRACTION_STATE frame (:data:`WIRE_SIGNALS`); ``slot`` (N, 8).
    """

    metrics_key = "metrics"
    stats_key = "detector"

    scenario: str
    conditions: dict[str, float]
    two_stage: bool
    truth: np.ndarray
    max_slip_mps: np.ndarray
    state: np.ndarray
    probabilities: np.ndarray
    raw_class: np.ndarray
    raw: np.ndarray

    def _summary_head(self) -> dict[str, Any]:
        return {"scenario": self.scenario, "conditions": self.conditions, "two_stage": self.two_stage}


def sim_manoeuvre(scenario: str) -> Manoeuvre:
    """The one-run manoeuvre of :data:`SIM_SCENARIOS` ``scenario``."""
    if scenario not in SIM_SCENARIOS:
        raise EdgeValueError(f"scenario must be one of {', '.join(SIM_SCENARIOS)}, got {scenario!r}")
    return TRACTION_SCENARIOS[scenario](**SIM_SCENARIOS[scenario])


def live_metrics(truth: np.ndarray, state: np.ndarray, valid: np.ndarray, rate_hz: float) -> dict[str, Any]:
    """State against the truth label over the valid cycles: accuracy, GRIP false alarms, TTD."""
    cls = np.where(valid, state - 1, -1)
    v = valid
    events = truth != 0
    ttd, missed = time_to_detect(cls, truth, rate_hz)
    return {
        "valid_fraction": float(v.mean()) if len(v) else 0.0,
        "state_accuracy": float(np.mean(cls[v] == truth[v])) if v.any() else None,
        "event_cycles": int(np.sum(events & v)),
        "event_cycles_detected": int(np.sum(events & v & (cls == truth))),
        "grip_false_alarm_cycles": int(np.sum(~events & v & (cls > 0))),
        "events": len(ttd) + missed, "events_detected": len(ttd),
        "time_to_detect_s": ttd[0] if len(ttd) == 1 else (float(np.mean(ttd)) if ttd else None),
    }


def run_traction_sim(
    bundle: Any = os.path.join("models", "traction_stage1.edgebundle"),
    scenario: str | Manoeuvre = "powerover",
    *,
    stage2: Any = None,
    duration_s: float | None = None,
    noise: str | Mapping[str, float] | None = "default",
    seed: int = 7,
    faults: FaultSchedule | None = None,
    backend: str = "auto",
    threshold: float | None = None,
    plot: str | os.PathLike | None = None,
    channel: str | None = None,
    can_root: str | None = None,
    at: Sequence[tuple[float, Callable[[Any], Any]]] = (),
) -> TractionSimResult:
    """Run the app against the plant in lockstep (see the module docstring). ``bundle``/``stage2``:
    paths or loaded ``edge.runtime`` models (a stage-1 path brings its stage 2). ``scenario``: a name
    of :data:`SIM_SCENARIOS` or a traction Manoeuvre of batch 1. ``seed`` seeds noise and faults.
    ``at``: ``(t_s, callable)`` pairs, each called once with the app when the simulated time reaches
    ``t_s`` (as :func:`hil_sim.rigs.van.run_van_sim`)."""
    from edge.apps.traction_detector import load_traction_models, open_traction_detector

    m = sim_manoeuvre(scenario) if isinstance(scenario, str) else scenario
    if m.batch != 1 or m.traction_event is None:
        raise EdgeValueError(f"the rig drives one car through one traction event; {m.name!r} has batch {m.batch} "
                             f"and event {m.traction_event}")
    noise_std = noise_table(noise, DEFAULT_SENSOR_NOISE)
    clock = SimClock()
    plant = VehiclePlant(m.vehicle, road=m.road, initial_speed_mps=float(np.ravel(m.initial_speed_mps)[0]),
                         driver=m.driver, control_period_s=0.01)
    plant.attach(clock)
    event = m.traction_event
    labeller = SlipHysteresisLabeller(event.threshold_mps, event.exit_multiplier, event.label, event.history)
    event_class = CLASSES.index(event.label)

    def signals_at(t_s: float) -> dict[str, float]:
        plant.advance_to(t_s)     # a frame carries the plant's state at its send instant
        return plant.signals(t_s)

    sensors = noisy_sensors(signals_at, noise_std, np.random.default_rng(seed))
    faults = faults if faults is not None else FaultSchedule(seed=seed)
    model, stage2_model, loaded = load_traction_models(bundle, stage2=stage2, backend=backend)
    try:
        with CanRig(clock, sensors, messages=ECU_MESSAGES, mapping="formula_student", node_name="fs_ecu",
                    channel_prefix="fs", faults=faults, channel=channel, can_root=can_root) as rig:
            app = rig.attach(open_traction_detector(model, rig.app_bus, rig.mapping, stage2=stage2_model, db=rig.db,
                                                    clock=clock, threshold=threshold))

            def record(det, tick) -> dict[str, Any]:
                truth = plant.signals(tick.start_s)
                slip = max(abs(truth[f"true_slip_{w}_mps"]) for w in WHEELS)
                label = labeller.update(slip)
                return {"t": det.t_s, "truth": event_class if label == event.label else 0, "slip": slip,
                        "state": det.state, "valid": det.valid, "p": det.probabilities, "cls": det.raw_class,
                        "reason": det.reason, "raw": det.raw}

            loop_stats, rows = rig.run(m.duration_s if duration_s is None else duration_s, record, STATE_MESSAGE,
                                       WIRE_SIGNALS, at=at)
            common = rig.result_fields(loop_stats, rows)
            valid = common["valid"]
            truth = np.array(rows["truth"], dtype=np.int64)
            state = np.array(rows["state"], dtype=np.int64)
            metrics = live_metrics(truth, state, valid, app.rate_hz)
            result = TractionSimResult(
                **common, metrics=metrics, scenario=m.name,
                conditions={k: float(np.ravel(v)[0]) for k, v in m.conditions.items()}, two_stage=app.two_stage,
                truth=truth, max_slip_mps=np.array(rows["slip"]), state=state,
                probabilities=np.array(rows["p"], dtype=np.float64).reshape(len(valid), -1),
                raw_class=np.array(rows["cls"], dtype=np.int64),
                raw=np.array(rows["raw"], dtype=np.float64).reshape(len(valid), -1))
    finally:
        for mdl in loaded:
            mdl.close()
    if plot is not None:
        result.plot_path = plot_traction_sim(result, plot)
    return result


def plot_traction_sim(result: TractionSimResult, path: str | os.PathLike) -> str:
    """Max wheel slip, truth vs detected state, and the class probabilities over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(10, 7.5), sharex=True)
    t = result.t_s
    axes[0].plot(t, result.max_slip_mps, color="black", lw=1.2)
    axes[0].set_ylabel("max |slip| [m/s]")
    axes[1].step(t, result.truth + 1, where="post", color="black", lw=1.4, label="truth (slip hysteresis)")
    axes[1].step(t, result.state, where="post", color="tab:orange", lw=1.1, ls="--", label="detector state")
    axes[1].set_yticks(range(len(CLASSES) + 1))
    axes[1].set_yticklabels(("UNKNOWN",) + CLASSES, fontsize=7)
    axes[1].legend(loc="upper right", fontsize=8)
    for k, name in enumerate(CLASSES):
        axes[2].plot(t, result.probabilities[:, k], lw=1.0, label=name)
    axes[2].set_ylabel("probability")
    axes[2].set_xlabel("time [s]")
    axes[2].legend(loc="upper right", fontsize=7, ncol=3)
    for ax in axes:
        ax.grid(alpha=0.3)
        if (~result.valid).any():
            ax.fill_between(t, 0, 1, where=~result.valid, transform=ax.get_xaxis_transform(), color="tab:red",
                            alpha=0.12, step="post")
    m = result.metrics
    ttd = "-" if m["time_to_detect_s"] is None else f"{m['time_to_detect_s']:+.2f} s"
    acc = "-" if m["state_accuracy"] is None else f"{m['state_accuracy']:.3f}"
    fig.suptitle(f"traction detector ({'two-stage' if result.two_stage else 'single-stage'} {result.backend}), "
                 f"lockstep HIL: {result.scenario}; state accuracy {acc}, TTD {ttd}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


def run_from_args(args: argparse.Namespace) -> int:
    """``edge run traction --sim``: run the rig with the CLI's options and print the figures."""
    faults = frame_loss_faults(args.frame_loss, target="FS_WHEEL_SPEEDS")
    result = run_traction_sim(args.bundle, args.scenario, stage2=args.stage2, duration_s=args.duration, faults=faults,
                              backend=args.backend, threshold=args.threshold, plot=args.plot)
    def lines():
        m, summary = result.metrics, result.summary()
        acc = "-" if m["state_accuracy"] is None else f"{m['state_accuracy']:.3f}"
        ttd = "-" if m["time_to_detect_s"] is None else f"{m['time_to_detect_s']:+.2f} s"
        yield (f"edge run traction --sim: {result.scenario} {result.conditions}, {summary['cycles']} cycles at 20 Hz, "
               f"{summary['valid_cycles']} valid; {'two-stage' if result.two_stage else 'single-stage'} "
               f"{result.backend} {result.artifact}")
        yield (f"  state accuracy {acc}, events detected {m['events_detected']}/{m['events']}, time to detect {ttd}, "
               f"GRIP false-alarm cycles {m['grip_false_alarm_cycles']}")
        yield f"  detector: {result.app_stats}"

    return print_report(result, args.json, lines)
