"""What recording costs the control loop per cycle, side by side with not recording, in one run.

A lockstep HIL run of the van is recorded once (its CAN frames and cycles); then the same recorded
cycles are stepped through the van app over and over, interleaved in blocks: bare (a replay bus), and
recording (the bus behind a RecordingBus tap and the step wrapped by ``Recorder.recording_step``, a
Recorder writing a fresh directory on its own thread). Each step starts at its deadline on a 100 Hz
grid of the wall clock (``--paced``, the default: the loop sleeps between cycles as a FixedRateLoop
does, and the writer thread works in those sleeps; ``--no-paced`` steps back to back, the writer then
competes with every step). The figures, per mode: the step's wall-clock time on the loop thread
(``time.perf_counter``) p50, mean, p99 and max in µs; the cycle's end past its deadline (wake-up
lateness + step) p99; and the share of cycles that ended more than one period (10 ms) after their
deadline, i.e. missed it. Then the differences, and the added mean as a % of the 10 ms period. The
writer thread's own CPU is not on the loop thread; on a 2-core Pi it competes for a core, which is why
the recorder's queue is bounded and drops are counted (reported here too).

    PYTHONPATH=. python benchmarks/recorder_cost.py [--seconds 10] [--blocks 10] [--no-paced]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

import numpy as np

from edge.apps.van_estimator import DEFAULT_BUNDLE, open_van_estimator
from edge.record import Recorder, RecordingBus, open_log
from edge.record.replay import ReplayBus, ReplayClock, _tick, recorded_mapping

PERIOD_S = 0.01


def step_times(rec, recorder_dir: str | None, paced: bool) -> tuple[np.ndarray, np.ndarray, dict]:
    """(wall-clock seconds per app step, seconds each cycle ended after its deadline, the recorder's
    stats) over the recording's cycles, with or without a recorder."""
    with tempfile.TemporaryDirectory() as work:
        mapping, db = recorded_mapping(rec, workdir=work)
    clock, bus = ReplayClock(rec.cycles[0].t_s), ReplayBus()
    recorder = Recorder(recorder_dir, metadata={"app": "van"}) if recorder_dir else None
    app_bus = RecordingBus(bus, recorder, clock) if recorder else bus
    times, late = [], []
    perf = time.perf_counter
    with open_van_estimator(DEFAULT_BUNDLE, app_bus, mapping, db=db, clock=clock, with_slot=False,
                            backend="tflite") as app:
        step = recorder.recording_step(app) if recorder else app.step
        t0 = perf() + PERIOD_S
        for k, cycle in enumerate(rec.cycles):
            deadline = t0 + k * PERIOD_S
            if paced:
                wait = deadline - perf()
                if wait > 0:
                    time.sleep(wait)
            clock.t_s = cycle.t_s
            bus.load(cycle.frames)
            tick = _tick(cycle.record, k, cycle.t_s, PERIOD_S)
            started = perf()
            step(tick)
            ended = perf()
            times.append(ended - started)
            late.append(ended - deadline if paced else ended - started)
    stats = {}
    if recorder:
        recorder.close()
        stats = recorder.stats()
    return np.array(times), np.array(late), stats


def figures(exec_s: np.ndarray, late_s: np.ndarray) -> dict[str, float]:
    us = exec_s * 1e6
    return {"p50": round(float(np.median(us)), 1), "mean": round(float(us.mean()), 1),
            "p99": round(float(np.percentile(us, 99)), 1), "max": round(float(us.max()), 1),
            "end_after_deadline_p99_us": round(float(np.percentile(late_s, 99)) * 1e6, 1),
            "missed_deadline_pct": round(100.0 * float(np.mean(late_s > PERIOD_S)), 3)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="simulated seconds of the recorded HIL run")
    parser.add_argument("--blocks", type=int, default=10, help="interleaved bare/recording blocks")
    parser.add_argument("--paced", action=argparse.BooleanOptionalAction, default=True,
                        help="start each step at its deadline on a 100 Hz wall-clock grid (default) or back to back")
    args = parser.parse_args()
    from hil_sim.rigs.van import run_van_sim

    with tempfile.TemporaryDirectory() as tmp:
        run_van_sim(DEFAULT_BUNDLE, duration_s=args.seconds, record=os.path.join(tmp, "source"))
        rec = open_log(os.path.join(tmp, "source"))
        runs: dict[str, list] = {"bare": [], "recording": []}
        drops = 0
        for b in range(args.blocks):
            for mode in (("bare", "recording") if b % 2 == 0 else ("recording", "bare")):   # ABBA: no order bias
                t, late, stats = step_times(rec, os.path.join(tmp, f"r{b}") if mode == "recording" else None,
                                            args.paced)
                runs[mode].append((t, late))
                drops += sum(stats.get("drops", {}).values())
    out: dict = {"cycles_each": int(sum(len(t) for t, _ in runs["bare"])), "paced_100hz": args.paced,
                 "frames_per_cycle": round(sum(len(c.frames) for c in rec.cycles) / len(rec.cycles), 2)}
    for mode, parts in runs.items():
        out[mode + "_us"] = figures(np.concatenate([t for t, _ in parts]), np.concatenate([x for _, x in parts]))
    bare, recd = out["bare_us"], out["recording_us"]
    out.update({"added_us_p50": round(recd["p50"] - bare["p50"], 1), "added_us_mean": round(recd["mean"] - bare["mean"], 1),
                "added_us_p99": round(recd["p99"] - bare["p99"], 1),
                "added_pct_of_100hz_period_mean": round((recd["mean"] - bare["mean"]) / (PERIOD_S * 1e6) * 100, 3),
                "ratio_mean": round(recd["mean"] / bare["mean"], 3), "drops": drops})
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
