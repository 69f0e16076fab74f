"""The tyre-load estimator in lockstep HIL: quarter car on a bump track → virtual ECU → ``edge_sim`` CAN → the app → CAN + slot.

:func:`run_tyre_load_sim` wires, on one :class:`~hil_sim.clock.SimClock`:

- a :class:`BumpTrackPlant`: :class:`~hil_sim.plants.quarter_car.QuarterCar` (batch 1) driven at a
  constant speed over three half-cosine bumps (:func:`~hil_sim.scenarios.bumps.bump_profile`); by
  default seed 003's test track, 6 km/h over bumps of 1, 7 and 5 cm, which training never saw (the
  training grid has three equal bumps per run);
- a :class:`~hil_sim.devices.can_node.VirtualCanNode` (the corner's ECU) that encodes the corner's
  signals with the training set's Gaussian sensor noise (seeded) into ``CORNER_FL_SUSPENSION`` and
  ``CORNER_FL_WHEEL`` every 10 ms on ``can.Bus(interface="edge_sim")``, with faults from a
  :class:`~hil_sim.faults.FaultSchedule`, and the true tyre load in ``CORNER_FL_REFERENCE`` (a
  wheel-force transducer: the mapping's target, what a recording trains the recipe on, ``--from-log``);
- the device app, :class:`edge.apps.tyre_load_estimator.TyreLoadEstimator`, on its own ``edge_sim``
  bus object with the shipped ``tyre_load`` mapping, publishing ``TYRE_LOAD_ESTIMATE`` back and
  writing its slot.

Each 10 ms cycle it records the plant's true tyre load, the app's quarter-car and hybrid loads and
decoded sensors, the ``TYRE_LOAD_ESTIMATE`` frame as the ECU decodes it and the slot as a
:class:`~edge.control.handoff.SlotReader` reads it. RMSE (kN) of the quarter car and of the hybrid
against the truth over the valid cycles, and an optional PNG, come out.

Not modelled: as :mod:`hil_sim.rigs.van` (no transport latency, arbitration or bus load; white
sensor noise only), and the quarter car's own limits (:mod:`hil_sim.plants.quarter_car`: no pitch,
so no rear wheel; no tyre enveloping).

Example::

    result = run_tyre_load_sim("models/hybrid_tyre_load.edgebundle", plot="tyre_load.png")
    result.metrics["hybrid_rmse_kn"], result.app_stats["invalid_cycles"]
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Iterable, Sequence

import numpy as np

from edge.apps.tyre_load_estimator import DEFAULT_BUNDLE, open_tyre_load_estimator
from edge.errors import EdgeValueError
from hil_sim.plants.quarter_car import QuarterCar, QuarterCarParams
from hil_sim.rigs import can_rig
from hil_sim.scenarios.bumps import DEFAULT_BUMP_NOISE, KMH, bump_profile

if TYPE_CHECKING:
    from typing_extensions import Unpack  # typing's own from Python 3.11

#: Seed 003's test track: 6 km/h over bumps of 1, 7 and 5 cm.
TEST_SPEED_KMH = 6.0
TEST_BUMPS_M = (0.01, 0.07, 0.05)
#: Seed 003's tyre-load RMSE, physics → hybrid (its units: presumably kN).
SEED_FIGURES = {"physics": 0.0389, "hybrid": 0.0174}


class BumpTrackPlant:
    """The quarter car at a constant ``speed_kmh`` over bumps of ``bumps_m``, advanced on demand.

    :meth:`advance_to` steps the corner from its last time to ``t_s`` with the road under the tyre
    going linearly to its height at ``t_s`` (as :func:`~hil_sim.scenarios.bumps.run_bump_track`
    steps the training runs, one sample period at a time). :meth:`signals` answers in the
    ``tyre_load`` mapping's names and units plus the truth ``true_tyre_load_n``.
    """

    def __init__(self, speed_kmh: float = TEST_SPEED_KMH, bumps_m: Sequence[float] = TEST_BUMPS_M,
                 params: QuarterCarParams | None = None):
        if not (math.isfinite(speed_kmh) and speed_kmh > 0):
            raise EdgeValueError(f"speed_kmh must be > 0, got {speed_kmh}")
        if not bumps_m or not all(math.isfinite(h) and 0 <= h <= 0.3 for h in bumps_m):
            raise EdgeValueError(f"bumps_m must be heights in 0..0.3 m, got {list(bumps_m)}")
        self.speed_mps = float(speed_kmh) * KMH
        self.bumps_m = tuple(float(h) for h in bumps_m)
        self.car = QuarterCar(params, batch=1)
        self.t_s = 0.0

    def road_height_m(self, t_s: float) -> float:
        return float(bump_profile(np.array([self.speed_mps * t_s]), self.bumps_m)[0])

    def track_duration_s(self, first_at_m: float = 5.0, spacing_m: float = 8.0, after_m: float = 6.0) -> float:
        """Seconds from the start until ``after_m`` past the last bump (the profile's default layout)."""
        return (first_at_m + spacing_m * (len(self.bumps_m) - 1) + after_m) / self.speed_mps

    def advance_to(self, t_s: float) -> None:
        dt = float(t_s) - self.t_s
        if dt > 1e-12:
            self.car.step(dt, self.road_height_m(t_s))
            self.t_s = float(t_s)

    def signals(self, t_s: float) -> dict[str, float]:
        self.advance_to(t_s)
        s = {k: float(v[0]) for k, v in self.car.signals().items()}
        s["speed_mps"] = self.speed_mps
        return s


@dataclass(kw_only=True)
class TyreLoadSimResult(can_rig.CascadeResult):
    """The tyre-load rig's run (:class:`~hil_sim.rigs.can_rig.CascadeResult` plus): the track
    (``speed_kmh``, ``bumps_m``); ``truth``, ``estimate`` (hybrid; the held value when invalid) and
    ``physics`` (N,) in N; ``wire`` (N, 2) ``TYRE_LOAD_ESTIMATE``; ``slot`` (N, 3). ``metrics``: RMSE
    of the quarter car and of the hybrid over the valid cycles, kN."""

    speed_kmh: float
    bumps_m: tuple[float, ...]
    truth: np.ndarray
    estimate: np.ndarray

    def _summary_head(self) -> dict[str, Any]:
        return {"speed_kmh": self.speed_kmh, "bumps_m": list(self.bumps_m)}


def _rmse_kn(a: np.ndarray, b: np.ndarray) -> float | None:
    rmse_n = can_rig.rmse(a, b)
    return None if rmse_n is None else rmse_n / 1e3


class TyreLoadRig(can_rig.CanRigSpec):
    """The tyre-load rig (see the module docstring): the corner at ``speed_kmh`` over ``bumps_m``,
    by default until 6 m past the last bump. The plant advances on demand (no ticker of its own)."""

    messages, mapping = ("CORNER_FL_SUSPENSION", "CORNER_FL_WHEEL"), "tyre_load"
    reference_messages = ("CORNER_FL_REFERENCE",)   # the truth, as a wheel-force transducer sends it
    node_name, channel_prefix, answer_message = "corner_ecu", "tyre", "TYRE_LOAD_ESTIMATE"
    answer_signals, lost_message = ("TyreLoad", "EstimateValid"), "CORNER_FL_SUSPENSION"
    default_noise, app_opener = DEFAULT_BUMP_NOISE, staticmethod(open_tyre_load_estimator)

    def __init__(self, speed_kmh: float = TEST_SPEED_KMH, bumps_m: Sequence[float] = TEST_BUMPS_M):
        self.plant = BumpTrackPlant(speed_kmh, bumps_m)
        self.speed_kmh, self.bumps_m = float(speed_kmh), tuple(float(h) for h in bumps_m)
        self.duration_s = self.plant.track_duration_s()

    def signals_at(self, t_s: float) -> dict[str, float]:
        return self.plant.signals(t_s)

    def record(self, est: Any, tick: Any) -> dict[str, Any]:
        self.plant.advance_to(tick.start_s)
        truth = float(self.plant.car.signals()["true_tyre_load_n"][0])
        return {"t": est.t_s, "truth": truth, "est": est.tyre_load_n, "pm": est.tyre_load_pm_n,
                "valid": est.valid, "reason": est.reason, "x": est.sensors}

    def result(self, app: Any, rows: dict[str, list], common: dict[str, Any]) -> TyreLoadSimResult:
        valid = common["valid"]
        truth, est, pm = (can_rig.rows_array(rows, k) for k in ("truth", "est", "pm"))
        metrics = {"physics_rmse_kn": _rmse_kn(pm[valid], truth[valid]),
                   "hybrid_rmse_kn": _rmse_kn(est[valid], truth[valid]),
                   "truth_std_kn": float(np.std(truth[valid])) / 1e3 if valid.any() else None,
                   "valid_fraction": can_rig.valid_fraction(valid),
                   "seed_rmse": SEED_FIGURES}
        return TyreLoadSimResult(**common, metrics=metrics, speed_kmh=self.speed_kmh, bumps_m=self.bumps_m, truth=truth,
                                 estimate=est, physics=pm, sensors=can_rig.rows_array(rows, "x", -1),
                                 physics_resets=app.physics_resets)

    def plot(self, result: TyreLoadSimResult, path: str | os.PathLike) -> str:
        return plot_tyre_load_sim(result, path)

    def report_lines(self, result: TyreLoadSimResult) -> Iterable[str]:
        m = result.metrics
        bumps = ", ".join(f"{h * 100:g}" for h in result.bumps_m)
        yield can_rig.report_head("tyre-load", f"{result.speed_kmh:g} km/h over {bumps} cm bumps", result, 100)
        if m["hybrid_rmse_kn"] is not None:
            yield (f"  tyre load RMSE quarter car {m['physics_rmse_kn']:.4f}  hybrid {m['hybrid_rmse_kn']:.4f} kN "
                   f"(truth std {m['truth_std_kn']:.4f} kN; seed 003: {SEED_FIGURES['physics']} -> "
                   f"{SEED_FIGURES['hybrid']})")
        yield f"  estimator: {result.app_stats}  physics resets: {result.physics_resets}"

    @classmethod
    def from_args(cls, args: Any) -> "TyreLoadRig":
        return cls(args.speed_kmh, parse_bumps_cm(args.bumps_cm))


def run_tyre_load_sim(bundle: Any = DEFAULT_BUNDLE, speed_kmh: float = TEST_SPEED_KMH,
                      bumps_m: Sequence[float] = TEST_BUMPS_M, *, duration_s: float | None = None,
                      **options: Unpack[can_rig.RigOptions]) -> TyreLoadSimResult:
    """Run the app against the corner in lockstep (see the module docstring). ``bundle``: a path, a
    loaded model or a flash target directory (hot reload). ``duration_s``: default until 6 m past the
    last bump. ``options`` (noise, seed, faults, backend, plot, channel, can_root, at,
    reload_options): :meth:`~hil_sim.rigs.can_rig.CanRigSpec.run`'s."""
    return TyreLoadRig(speed_kmh, bumps_m).run(bundle, duration_s=duration_s, **options)


def plot_tyre_load_sim(result: TyreLoadSimResult, path: str | os.PathLike) -> str:
    """Truth, quarter-car and hybrid tyre load (kN) over time; invalid cycles shaded."""
    fig, ax = can_rig.pyplot().subplots(1, 1, figsize=(10, 4.5))
    t = result.t_s
    ax.plot(t, result.truth / 1e3, color="tab:red", lw=1.4, label="plant (truth)")
    ax.plot(t, result.physics / 1e3, color="tab:blue", lw=0.8, alpha=0.8, label="quarter-car model")
    ax.plot(t, np.where(result.valid, result.estimate / 1e3, np.nan), color="tab:green", lw=1.0, ls="--",
            label=f"hybrid ({result.backend} {result.artifact})")
    can_rig.shade_invalid(ax, t, result.valid)
    m = result.metrics
    ax.set_title(f"tyre load: RMSE quarter car {can_rig.or_dash(m['physics_rmse_kn'])}, "
                 f"hybrid {can_rig.or_dash(m['hybrid_rmse_kn'])} "
                 f"kN over valid cycles", fontsize=10)
    ax.set_ylabel("front-left tyre load [kN]")
    bumps = ", ".join(f"{h * 100:g}" for h in result.bumps_m)
    return can_rig.finish_figure(fig, ax, path, title_size=11,
                                 title=f"cascaded hybrid tyre-load estimator, lockstep HIL over edge_sim CAN: "
                                       f"{result.speed_kmh:g} km/h over {bumps} cm bumps")


def parse_bumps_cm(text: str) -> tuple[float, ...]:
    """``--bumps-cm 1,7,5`` → (0.01, 0.07, 0.05) m."""
    try:
        heights = tuple(float(p) / 100.0 for p in text.split(",") if p.strip())
    except ValueError:
        raise EdgeValueError(f"--bumps-cm: expected comma-separated heights in cm, got {text!r}") from None
    if not heights:
        raise EdgeValueError(f"--bumps-cm: expected at least one height, got {text!r}")
    return heights


#: ``edge run tyre-load --sim``: the rig with the command line's options, its figures printed.
run_from_args = TyreLoadRig.run_from_args
#: ``edge campaign``'s run of ``edge run X --sim`` (the same rig and options, no printing).
simulate_from_args = TyreLoadRig.simulate_from_args
