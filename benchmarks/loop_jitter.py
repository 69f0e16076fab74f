"""Fixed-rate loop timing: FixedRateLoop (absolute deadlines, sleep + spin) vs a naive time.sleep(period) loop.

Both run the same small control step (a seqlock slot read, the failsafe check and a cascade PID
update: about what the balancer does per cycle) at 100 Hz and 1 kHz, one after the other in one run.

* period error: ``|start_k − start_(k−1) − period|`` per cycle, p50 and p99;
* cumulative drift: ``(start_last − start_first) − (cycles − 1)·period`` — how far the loop has
  fallen behind the wall clock after the run. A naive loop adds the step time and the sleep's
  overshoot to every period, so its drift grows with the run; absolute deadlines do not drift.

Both loops run twice: at normal priority, and with SCHED_FIFO where the system permits it (on a
loaded machine a normal-priority sleeper can wait milliseconds for its CPU; that hits both loops).

    python benchmarks/loop_jitter.py                  # 2 s per loop per rate and class, ~16 s in all
    python benchmarks/loop_jitter.py --seconds 5
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from edge.clock import MonotonicClock
from edge.control import (
    PID,
    CascadePID,
    Failsafe,
    FixedRateLoop,
    RealtimeOptions,
    SlotReader,
    SlotWriter,
    apply_realtime,
)


def make_step(reader: SlotReader, writer: SlotWriter):
    guard = Failsafe(0.5, safe_action=lambda: None)
    cascade = CascadePID(PID(0.05, 0.01, output_limits=(-0.2, 0.2)),
                         PID(3.0, 1.0, 0.05, derivative_cutoff_hz=30, output_limits=(-1, 1)))

    def work(dt_s: float) -> float:
        writer.write_values((0.01,))  # stands in for the inference process publishing
        s = reader.read()
        if guard.check(s):
            return cascade.update(0.0, 0.0, s["angle_rad"], dt_s)
        return 0.0

    return work


def naive_loop(period_s: float, cycles: int, work, realtime: RealtimeOptions | None) -> np.ndarray:
    starts = np.empty(cycles)
    report = apply_realtime(realtime)
    try:
        for k in range(cycles):
            starts[k] = time.monotonic()
            work(period_s)
            time.sleep(period_s)
    finally:
        report.undo()
    return starts


def fixed_loop(period_s: float, cycles: int, work, realtime: RealtimeOptions | None) -> np.ndarray:
    starts = np.empty(cycles)

    def step(tick):
        starts[tick.index if tick.index < cycles else -1] = tick.start_s
        work(tick.dt_s)

    stats = FixedRateLoop(period_s, clock=MonotonicClock(), overrun_policy="catch_up", realtime=realtime).run(step, cycles=cycles)
    assert stats.cycles == cycles
    return starts


def summarise(starts: np.ndarray, period_s: float) -> dict:
    err = np.abs(np.diff(starts) - period_s)
    return {
        "p50": float(np.percentile(err, 50)),
        "p99": float(np.percentile(err, 99)),
        "drift": float((starts[-1] - starts[0]) - (len(starts) - 1) * period_s),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=2.0, help="run length of each loop at each rate")
    ap.add_argument("--fifo-priority", type=int, default=20, help="SCHED_FIFO priority for the real-time rows (skipped if not permitted)")
    args = ap.parse_args(argv)
    writer = SlotWriter(("angle_rad",), label="jitter")
    reader = SlotReader(writer.name)
    work = make_step(reader, writer)
    fifo = RealtimeOptions(fifo_priority=args.fifo_priority)
    probe = apply_realtime(fifo)
    probe.undo()
    classes = [("normal", None)] + ([("SCHED_FIFO", fifo)] if not probe.refused else [])
    rows = []
    try:
        for cls, rt in classes:
            for rate in (100, 1000):
                period = 1.0 / rate
                cycles = int(args.seconds * rate)
                naive = summarise(naive_loop(period, cycles, work, rt), period)
                fixed = summarise(fixed_loop(period, cycles, work, rt), period)
                rows.append((cls, rate, naive, fixed))
    finally:
        reader.close()
        writer.close()
    us = 1e6
    print(f"\nloop timing, {args.seconds} s per loop per rate, same step in both (slot read + failsafe + cascade PID)")
    if probe.refused:
        print(f"  SCHED_FIFO rows skipped: {probe.refused[0]}")
    print(f"{'sched':<11}{'rate':>6} {'loop':<16}{'p50 err us':>12}{'p99 err us':>12}{'drift us':>12}")
    for cls, rate, naive, fixed in rows:
        for name, r in (("naive sleep", naive), ("FixedRateLoop", fixed)):
            print(f"{cls:<11}{rate:>5}Hz {name:<16}{r['p50'] * us:>12.1f}{r['p99'] * us:>12.1f}{r['drift'] * us:>12.1f}")
    print("\nratios (naive / FixedRateLoop, same scheduling class; > 1 means FixedRateLoop is better):")
    verdict = {}
    for cls, rate, naive, fixed in rows:
        p99_ratio = naive["p99"] / fixed["p99"] if fixed["p99"] > 0 else float("inf")
        p50_ratio = naive["p50"] / fixed["p50"] if fixed["p50"] > 0 else float("inf")
        print(f"  {cls:<11}{rate:>5} Hz: p50 {p50_ratio:7.1f}x   p99 {p99_ratio:6.1f}x   drift naive {naive['drift'] * 1e3:8.2f} ms "
              f"vs fixed {fixed['drift'] * 1e3:7.3f} ms")
        verdict.setdefault(cls, True)
        verdict[cls] &= fixed["p99"] <= 0.5 * naive["p99"] and abs(fixed["drift"]) <= max(fixed["p99"], 1e-4)
    print("  (fixed drift is the lateness of its last cycle relative to the first; it does not grow with run length)")
    for cls, ok in verdict.items():
        print(f"target (no drift; p99 period error <= 0.5x naive), {cls}: {'met' if ok else 'NOT met'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
