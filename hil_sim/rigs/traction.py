"""The traction-loss detector in lockstep HIL: FS plant → virtual ECU → ``edge_sim`` CAN → the app → CAN + slot.

:func:`run_traction_sim` wires, on one :class:`~hil_sim.clock.SimClock`:

- a :class:`~hil_sim.plants.vehicle.VehiclePlant` (FORMULA_STUDENT) driven through one of seed 001's
  events (:data:`SIM_SCENARIOS`: conditions of the recipe's held-out grid, never trained on);
- a :class:`~hil_sim.devices.can_node.VirtualCanNode` (the car's ECU) encoding the plant's sensor
  signals with seeded Gaussian noise (the training set's :data:`~hil_sim.scenarios.dataset.DEFAULT_SENSOR_NOISE`)
  into ``FS_WHEEL_SPEEDS``, ``FS_IMU_ACCEL``, ``FS_IMU_GYRO`` (10 ms) and ``FS_POWERTRAIN`` (20 ms),
  with faults from a :class:`~hil_sim.faults.FaultSchedule`, and the truth label in ``FS_REFERENCE``
  (10 ms; a test car's reference labeller: the mapping's target ``traction_class``, what a recording
  trains the recipe on, ``--from-log``);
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

import os
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Iterable

import numpy as np

from edge.apps.traction_detector import DEFAULT_BUNDLE, load_traction_models, open_traction_detector
from edge.apps.traction_features import CLASSES
from edge.errors import EdgeValueError
from hil_sim.plants.vehicle import WHEELS
from hil_sim.rigs import can_rig
from hil_sim.scenarios.dataset import DEFAULT_SENSOR_NOISE
from hil_sim.scenarios.labels import SlipHysteresisLabeller
from hil_sim.scenarios.manoeuvres import TRACTION_SCENARIOS, Manoeuvre
from hil_sim.scenarios.traction import time_to_detect

if TYPE_CHECKING:
    from typing_extensions import Unpack  # typing's own from Python 3.11

WIRE_SIGNALS = ("State", "StateValid", "ProbGrip", "ProbStandstill", "ProbLockup", "ProbPowerover", "ProbLiftoff",
                "ProbUndersteer", "AliveCounter")
#: The labels' rate: the app's and the training set's (seed 001's 20 Hz).
REFERENCE_RATE_HZ = 20.0
#: One run per event, at held-out conditions (:data:`hil_sim.scenarios.traction.HELD_OUT_GRID`).
SIM_SCENARIOS: dict[str, dict[str, Any]] = {
    "standstill": {"throttle": [0.75], "mu": [0.6]},
    "lockup": {"speeds_kmh": [78], "brake": [0.9], "mu": [0.6]},
    "powerover": {"mu": [0.6], "throttle": [0.9]},
    "liftoff": {"mu": [0.6], "corner_fraction": [0.93]},
    "understeer": {"mu": [0.6], "overspeed": [1.7]},
}


@dataclass(kw_only=True)
class TractionSimResult(can_rig.CanRigResult):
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


class TractionRig(can_rig.VehicleRig):
    """The traction rig (see the module docstring): ``scenario`` a name of :data:`SIM_SCENARIOS` or a
    traction Manoeuvre of batch 1; ``stage2``/``threshold`` as the app's. No hot reload."""

    messages = ("FS_WHEEL_SPEEDS", "FS_IMU_ACCEL", "FS_IMU_GYRO", "FS_POWERTRAIN")
    reference_messages = ("FS_REFERENCE",)   # the truth label, as a test car's reference labeller sends it
    mapping, node_name, channel_prefix = "formula_student", "fs_ecu", "fs"
    answer_message, answer_signals, lost_message = "FS_TRACTION_STATE", WIRE_SIGNALS, "FS_WHEEL_SPEEDS"
    default_noise = DEFAULT_SENSOR_NOISE
    hot_reload = False

    def __init__(self, scenario: str | Manoeuvre = "powerover", *, stage2: Any = None, threshold: float | None = None):
        m = sim_manoeuvre(scenario) if isinstance(scenario, str) else scenario
        if m.batch != 1 or m.traction_event is None:
            raise EdgeValueError(f"the rig drives one car through one traction event; {m.name!r} has batch {m.batch} "
                                 f"and event {m.traction_event}")
        super().__init__(m)
        self.stage2, self.threshold = stage2, threshold
        self.event = event = m.traction_event
        self.labeller = SlipHysteresisLabeller(event.threshold_mps, event.exit_multiplier, event.label, event.history)
        self.event_class = CLASSES.index(event.label)
        # FS_REFERENCE's labeller: the same hysteresis fed the same true slips at the same 20 Hz instants
        # as the truth record() keeps, stepped where the ECU encodes (its frames go out before the app's cycle)
        self.reference = SlipHysteresisLabeller(event.threshold_mps, event.exit_multiplier, event.label, event.history)
        self.reference_class = 0

    def load_models(self, bundle: Any, backend: str) -> tuple[Any, tuple]:
        model, self.stage2, loaded = load_traction_models(bundle, stage2=self.stage2, backend=backend)
        return model, loaded

    def open_app(self, model: Any, rig: Any, *, backend: str, reload_options: dict[str, Any]) -> Any:
        return open_traction_detector(model, rig.app_bus, rig.mapping, stage2=self.stage2, db=rig.db, clock=rig.clock,
                                      threshold=self.threshold)

    def signals_at(self, t_s: float) -> dict[str, float]:
        s = super().signals_at(t_s)
        if abs(t_s * REFERENCE_RATE_HZ - round(t_s * REFERENCE_RATE_HZ)) < 1e-6:   # a 20 Hz labelling instant
            slip = max(abs(s[f"true_slip_{w}_mps"]) for w in WHEELS)
            self.reference_class = self.event_class if self.reference.update(slip) == self.event.label else 0
        s["traction_class"] = self.reference_class
        return s

    def record(self, det: Any, tick: Any) -> dict[str, Any]:
        truth = self.plant.signals(tick.start_s)
        slip = max(abs(truth[f"true_slip_{w}_mps"]) for w in WHEELS)
        label = self.labeller.update(slip)
        return {"t": det.t_s, "truth": self.event_class if label == self.event.label else 0, "slip": slip,
                "state": det.state, "valid": det.valid, "p": det.probabilities, "cls": det.raw_class,
                "reason": det.reason, "raw": det.raw}

    def result(self, app: Any, rows: dict[str, list], common: dict[str, Any]) -> TractionSimResult:
        truth, state = (can_rig.rows_array(rows, k, dtype=np.int64) for k in ("truth", "state"))
        m = self.manoeuvre
        return TractionSimResult(
            **common, metrics=live_metrics(truth, state, common["valid"], app.rate_hz), scenario=m.name,
            conditions={k: float(np.ravel(v)[0]) for k, v in m.conditions.items()}, two_stage=app.two_stage,
            truth=truth, max_slip_mps=np.array(rows["slip"]), state=state,
            probabilities=can_rig.rows_array(rows, "p", -1), raw_class=can_rig.rows_array(rows, "cls", dtype=np.int64),
            raw=can_rig.rows_array(rows, "raw", -1))

    def plot(self, result: TractionSimResult, path: str | os.PathLike) -> str:
        return plot_traction_sim(result, path)

    def report_lines(self, result: TractionSimResult) -> Iterable[str]:
        m = result.metrics
        acc, ttd = can_rig.or_dash(m["state_accuracy"], ".3f"), can_rig.or_dash(m["time_to_detect_s"], "+.2f", " s")
        stages = "two-stage " if result.two_stage else "single-stage "
        yield can_rig.report_head("traction", f"{result.scenario} {result.conditions}", result, 20, stages)
        yield (f"  state accuracy {acc}, events detected {m['events_detected']}/{m['events']}, time to detect {ttd}, "
               f"GRIP false-alarm cycles {m['grip_false_alarm_cycles']}")
        yield f"  detector: {result.app_stats}"

    @classmethod
    def from_args(cls, args: Any) -> "TractionRig":
        return cls(args.scenario, stage2=args.stage2, threshold=args.threshold)


def run_traction_sim(bundle: Any = DEFAULT_BUNDLE, scenario: str | Manoeuvre = "powerover", *, stage2: Any = None,
                     threshold: float | None = None, duration_s: float | None = None,
                     **options: Unpack[can_rig.RigOptions]) -> TractionSimResult:
    """Run the app against the plant in lockstep (see the module docstring). ``bundle``/``stage2``:
    paths or loaded ``edge.runtime`` models (a stage-1 path brings its stage 2). ``scenario``: a name
    of :data:`SIM_SCENARIOS` or a traction Manoeuvre of batch 1; ``duration_s`` defaults to its own.
    ``threshold``: the detector's (default: the bundle's). ``options`` (noise, seed, faults, backend,
    plot, channel, can_root, at): :meth:`~hil_sim.rigs.can_rig.CanRigSpec.run`'s."""
    return TractionRig(scenario, stage2=stage2, threshold=threshold).run(bundle, duration_s=duration_s, **options)


def plot_traction_sim(result: TractionSimResult, path: str | os.PathLike) -> str:
    """Max wheel slip, truth vs detected state, and the class probabilities over time."""
    fig, axes = can_rig.pyplot().subplots(3, 1, figsize=(10, 7.5), sharex=True)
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
    axes[2].legend(loc="upper right", fontsize=7, ncol=3)
    for ax in axes:
        can_rig.shade_invalid(ax, t, result.valid, color="tab:red", alpha=0.12, step="post", label=None)
    m = result.metrics
    acc, ttd = can_rig.or_dash(m["state_accuracy"], ".3f"), can_rig.or_dash(m["time_to_detect_s"], "+.2f", " s")
    return can_rig.finish_figure(fig, axes, path,
                                 title=f"traction detector ({'two-stage' if result.two_stage else 'single-stage'} "
                                       f"{result.backend}), lockstep HIL: {result.scenario}; state accuracy {acc}, "
                                       f"TTD {ttd}")


#: ``edge run traction --sim``: the rig with the command line's options, its figures printed.
run_from_args = TractionRig.run_from_args
#: ``edge campaign``'s run of ``edge run X --sim`` (the same rig and options, no printing).
simulate_from_args = TractionRig.simulate_from_args
