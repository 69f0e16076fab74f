"""The traction-loss detector on other cars: per-car GRIP false alarms, event recall and time-to-detect.

``python -m export.recipes.traction_loss --cross-car models`` (the bundles in ``models``).

For every car of :func:`cross_car_set` — in-family draws of the training family and held-out cars
outside it — the held-out scenarios (:data:`hil_sim.scenarios.traction.HELD_OUT_GRID`: the five events
plus normal driving, i.e. hard braking just under lock-up and steady cornering, which made the false
alarms on the foreign car of issue 16) are simulated on that car with their own noise draw, windowed
by the device's feature code, and run through ``edge.runtime`` one window at a time, for the FP32
ONNX and the INT8 TFLite artifact of the single-stage and the two-stage detector. Per car and
artifact:

- ``grip_fp_rate`` — the share of GRIP windows called an event (goal ≤ 2 %), also per scenario
  (``grip_fp_rate_by_scenario``: the braking and cornering runs are where false alarms came from);
- ``event_recall`` — the share of event windows called an event (any event class);
- ``time_to_detect`` — seed 001's TTD over the labelled events (detected / events, mean, median s);
- ``published_state`` — the same figures for the app's debounced state (its state machine, defaults,
  over each run's windows): what the device puts on CAN;
- ``out_of_envelope`` — the share of windows outside the bundle's training envelope, when the bundle
  records one (such windows are not called events by the app: see :mod:`edge.apps.traction_detector`).

Example::

    report = evaluate_cars("models", cross_car_set())      # hil_sim.scenarios.traction.cross_car_set
    print(cross_car_table(report))
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

ARTIFACTS = {"FP32": "model.onnx", "INT8": "model_int8.tflite"}
#: Scenarios whose GRIP windows are normal driving next to an event's limit.
NORMAL_DRIVING = ("braking", "cornering")


def per_car_report(pred: np.ndarray, labels: np.ndarray, runs: np.ndarray, scenario_of_run: Sequence[str],
                   flagged: np.ndarray | None = None) -> dict[str, Any]:
    """GRIP FP rate (overall and per scenario), window event recall, TTD, from class-id predictions."""
    from hil_sim.scenarios.traction import time_to_detect_summary

    grip = labels == 0
    event = ~grip
    scenario = np.asarray(scenario_of_run)[runs]
    by_scenario = {}
    for name in sorted(set(scenario_of_run)):
        sel = grip & (scenario == name)
        if sel.any():
            by_scenario[name] = {"grip_windows": int(sel.sum()), "grip_fp_rate": float(np.mean(pred[sel] != 0))}
    out = {
        "windows": int(len(labels)), "grip_windows": int(grip.sum()), "event_windows": int(event.sum()),
        "grip_fp_rate": float(np.mean(pred[grip] != 0)) if grip.any() else 0.0,
        "event_recall": float(np.mean(pred[event] != 0)) if event.any() else None,
        "class_accuracy_on_events": float(np.mean(pred[event] == labels[event])) if event.any() else None,
        "grip_fp_rate_by_scenario": by_scenario,
        "time_to_detect": time_to_detect_summary(pred, labels, runs),
    }
    if flagged is not None:
        out["out_of_envelope"] = float(np.mean(flagged))
    return out


def _car_windows(car: Any, grid: Mapping[str, Any], noise_seed: int):
    from hil_sim.scenarios.traction import simulate_runs, windows

    runs = simulate_runs(grid, noise_seed=noise_seed, vehicle=car)
    x, y, run_of = windows(runs)
    return x, y, run_of, [r.scenario for r in runs]


@dataclasses.dataclass
class Detector:
    """One detector's outputs over the windows: P over CLASSES (N, 6), its class decision (N,) and the
    state machine's entry threshold the app uses with it."""

    probabilities: np.ndarray
    classes: np.ndarray
    enter_threshold: float


def detectors_in(models_dir: Path) -> tuple[str, ...]:
    """The detectors whose bundles ``models_dir`` holds: ``single`` (traction_gru) and/or ``two_stage``
    (stage 1 and stage 2 both)."""
    from export.recipes.traction_loss import BUNDLES

    present = {role for role, file in BUNDLES.items() if (models_dir / file).exists()}
    return tuple(d for d, roles in (("single", {"single"}), ("two_stage", {"stage1", "stage2"})) if roles <= present)


def _predictions(models_dir: Path, x: np.ndarray) -> dict[str, dict[str, Detector]]:
    """Detector (single / two-stage, those in ``models_dir``) → precision → :class:`Detector`, every window
    through edge.runtime. The probabilities are the app's (:meth:`edge.apps.traction_detector.TractionDetector._infer`)."""
    from edge.bundle import read_bundle
    from edge.runtime import load
    from export.recipes.traction_loss import BUNDLES, runtime_logits, softmax, two_stage_predict

    detectors = detectors_in(models_dir)
    out: dict[str, dict[str, Detector]] = {d: {} for d in detectors}
    roles = [r for r, d in (("single", "single"), ("stage1", "two_stage"), ("stage2", "two_stage")) if d in detectors]
    for precision, artifact in ARTIFACTS.items():
        logits = {}
        for role in roles:
            with load(models_dir / BUNDLES[role], artifact=artifact) as model:
                logits[role] = runtime_logits(model, x)
        if "single" in detectors:
            p_single = softmax(logits["single"])
            out["single"][precision] = Detector(p_single, p_single.argmax(1), 0.5)
        if "two_stage" in detectors:
            threshold = read_bundle(models_dir / BUNDLES["stage1"]).manifest.raw["training"]["two_stage"]["threshold"]
            p_event = softmax(logits["stage1"])[:, 1:]
            p_two = np.concatenate([1.0 - p_event, p_event * softmax(logits["stage2"])], axis=1)
            out["two_stage"][precision] = Detector(
                p_two, two_stage_predict(logits["stage1"], logits["stage2"], threshold), threshold)
    return out


def published_states(det: Detector, runs: np.ndarray, flagged: np.ndarray | None) -> np.ndarray:
    """What the app publishes per window, as class ids (−1: UNKNOWN): the debounced
    :class:`~edge.apps.traction_detector.TractionStateMachine` with the app's defaults, fresh per run and
    after every out-of-envelope window (the app's invalid cycle; it resets the machine on resuming)."""
    from edge.apps.traction_detector import TractionStateMachine

    out = np.empty(len(runs), np.int64)
    machine = TractionStateMachine(det.enter_threshold)
    previous_run, invalid = None, True
    for k in range(len(runs)):
        if flagged is not None and flagged[k]:
            out[k], invalid = -1, True
            continue
        if invalid or runs[k] != previous_run:
            machine.reset()
        previous_run, invalid = runs[k], False
        out[k] = machine.update(det.probabilities[k]) - 1        # state code GRIP = 1 → class id 0
    return out


def out_of_envelope(models_dir: Path, x: np.ndarray, role: str) -> np.ndarray | None:
    """Per window, whether the training envelope of ``role``'s bundle (:mod:`edge.runtime.envelope`; the
    check the app's :class:`~edge.apps.can_estimator.CanEstimator` makes on the model it runs first —
    the single stage, or stage 1) rejects it; None for a bundle without an envelope."""
    from edge.runtime import load
    from edge.runtime.envelope import envelope_of
    from export.recipes.traction_loss import BUNDLES

    with load(models_dir / BUNDLES[role], artifact=ARTIFACTS["FP32"]) as model:
        envelope = envelope_of(model)
    if envelope is None:
        return None
    return np.array([not envelope.inside(x[i:i + 1]) for i in range(len(x))])


def evaluate_cars(models_dir: str | Path, cars: Mapping[str, tuple[Any, str]], grid: Mapping[str, Any] | None = None,
                  noise_seed: int = 11, progress: Callable[[str], None] = lambda _m: None) -> dict[str, Any]:
    """Every car of ``cars`` (name → (VehicleParams, role)) on ``grid`` (default HELD_OUT_GRID), the
    detectors whose bundles ``models_dir`` holds (:func:`detectors_in`), FP32 and INT8; a noise seed no recipe trains or validates on (the recipe uses 1 and 2)."""
    from hil_sim.scenarios.traction import HELD_OUT_GRID

    models_dir = Path(models_dir)
    report: dict[str, Any] = {"set": "HELD_OUT_GRID (five events + hard braking under lock-up + steady cornering) "
                                     f"per car, noise seed {noise_seed}", "cars": {}}
    for name, (car, role) in cars.items():
        x, y, run_of, scenarios = _car_windows(car, grid or HELD_OUT_GRID, noise_seed)
        preds = _predictions(models_dir, x)
        per: dict[str, Any] = {"role": role, "detectors": {}}
        for detector, by_precision in preds.items():
            per["detectors"][detector] = {}
            flagged = out_of_envelope(models_dir, x, "single" if detector == "single" else "stage1")
            for precision, det in by_precision.items():
                pred = det.classes if flagged is None else np.where(flagged, 0, det.classes)  # not called: UNKNOWN
                m = per_car_report(pred, y, run_of, scenarios, flagged)
                state = published_states(det, run_of, flagged)
                m["published_state"] = per_car_report(np.maximum(state, 0), y, run_of, scenarios)
                per["detectors"][detector][precision] = m
        report["cars"][name] = per
        for detector, by_precision in per["detectors"].items():
            s = by_precision["INT8"]
            progress(f"[cross-car] {name} ({role}): {detector} INT8 GRIP FP {s['grip_fp_rate']:.1%}, "
                     f"recall {s['event_recall']:.3f}")
    return report


def cross_car_table(report: Mapping[str, Any]) -> str:
    """Markdown, one row per car × detector × precision."""
    rows = ["| car | role | detector | precision | GRIP FP | FP braking | FP cornering | event recall | "
            "events detected | mean TTD s | published-state GRIP FP / recall | out of envelope |",
            "|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name, per in report["cars"].items():
        for detector, by_precision in per["detectors"].items():
            for precision, m in by_precision.items():
                fp = m["grip_fp_rate_by_scenario"]
                cells = [f"{fp[s]['grip_fp_rate']:.1%}" if s in fp else "-" for s in NORMAL_DRIVING]
                ttd = m["time_to_detect"]
                mean = "-" if ttd["mean_s"] is None else f"{ttd['mean_s']:+.3f}"
                recall = "-" if m["event_recall"] is None else f"{m['event_recall']:.3f}"
                ood = f"{m['out_of_envelope']:.1%}" if "out_of_envelope" in m else "-"
                state = m["published_state"]
                state_recall = "-" if state["event_recall"] is None else f"{state['event_recall']:.3f}"
                rows.append(f"| {name} | {per['role']} | {detector.replace('_', '-')} | {precision} | "
                            f"{m['grip_fp_rate']:.1%} | {cells[0]} | {cells[1]} | {recall} | "
                            f"{ttd['detected']}/{ttd['events']} | {mean} | {state['grip_fp_rate']:.1%} / "
                            f"{state_recall} | {ood} |")
    return "\n".join(rows)
