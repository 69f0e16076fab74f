"""What recording costs the control loop per cycle, side by side with not recording, in one run.

A lockstep HIL run of the van is recorded once (its CAN frames and cycles); then the same recorded
cycles are stepped through the van app twice over, interleaved in blocks: bare (a replay bus), and
recording (the bus behind a RecordingBus tap and the step wrapped by ``Recorder.recording_step``, a
Recorder writing a fresh directory on its own thread). The figure is the step's wall-clock time on the
loop thread (``time.perf_counter``), mean and p99 in µs, the difference, and that difference as a
percentage of a 100 Hz period (10 ms). The writer thread's own CPU is not on the loop thread; on a
2-core Pi it competes for a core, which is why the recorder's queue is bounded and drops are counted
(reported here too).

    PYTHONPATH=. python benchmarks/recorder_cost.py [--seconds 20] [--blocks 6]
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


def step_times(rec, recorder_dir: str | None) -> tuple[np.ndarray, dict]:
    """Wall-clock seconds per app step over the recording's cycles, with or without a recorder."""
    with tempfile.TemporaryDirectory() as work:
        mapping, db = recorded_mapping(rec, workdir=work)
    clock, bus = ReplayClock(rec.cycles[0].t_s), ReplayBus()
    recorder = Recorder(recorder_dir, metadata={"app": "van"}) if recorder_dir else None
    app_bus = RecordingBus(bus, recorder, clock) if recorder else bus
    times = []
    with open_van_estimator(DEFAULT_BUNDLE, app_bus, mapping, db=db, clock=clock, with_slot=False,
                            backend="tflite") as app:
        step = recorder.recording_step(app) if recorder else app.step
        for k, cycle in enumerate(rec.cycles):
            clock.t_s = cycle.t_s
            bus.load(cycle.frames)
            tick = _tick(cycle.record, k, cycle.t_s, 0.01)
            started = time.perf_counter()
            step(tick)
            times.append(time.perf_counter() - started)
    stats = {}
    if recorder:
        recorder.close()
        stats = recorder.stats()
    return np.array(times), stats


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="simulated seconds of the recorded HIL run")
    parser.add_argument("--blocks", type=int, default=6, help="interleaved bare/recording blocks")
    args = parser.parse_args()
    from hil_sim.rigs.van import run_van_sim

    with tempfile.TemporaryDirectory() as tmp:
        run_van_sim(DEFAULT_BUNDLE, duration_s=args.seconds, record=os.path.join(tmp, "source"))
        rec = open_log(os.path.join(tmp, "source"))
        bare, recording, drops = [], [], 0
        for b in range(args.blocks):
            bare.append(step_times(rec, None)[0])
            t, stats = step_times(rec, os.path.join(tmp, f"r{b}"))
            recording.append(t)
            drops += sum(stats["drops"].values())
    bare_us, rec_us = np.concatenate(bare) * 1e6, np.concatenate(recording) * 1e6
    frames = sum(len(c.frames) for c in rec.cycles) / len(rec.cycles)
    out = {"cycles_each": int(bare_us.size), "frames_per_cycle": round(frames, 2),
           "bare_us": {"mean": round(float(bare_us.mean()), 1), "p50": round(float(np.median(bare_us)), 1),
                       "p99": round(float(np.percentile(bare_us, 99)), 1)},
           "recording_us": {"mean": round(float(rec_us.mean()), 1), "p50": round(float(np.median(rec_us)), 1),
                            "p99": round(float(np.percentile(rec_us, 99)), 1)},
           "added_us_mean": round(float(rec_us.mean() - bare_us.mean()), 1),
           "added_us_p50": round(float(np.median(rec_us) - np.median(bare_us)), 1),
           "added_pct_of_100hz_period_mean": round(float(rec_us.mean() - bare_us.mean()) / 10000 * 100, 3),
           "ratio_mean": round(float(rec_us.mean() / bare_us.mean()), 3), "drops": drops}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
