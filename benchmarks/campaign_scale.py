"""The campaign engine's scale: the same campaign serial vs Ray on this machine's cores, side by side.

    python benchmarks/campaign_scale.py                     # sizes 4 8 16, every core
    python benchmarks/campaign_scale.py --sizes 8 16 32 --json out.json

The campaign: ev-brake lockstep runs of ``--duration`` simulated seconds (default 3), each with one
CAN fault (frame loss, delay, bus-off at rotating onsets) and its own seed, i.e. real campaign rows,
judged and written to a Parquet table in a temporary directory. For each grid size N it runs the
same N runs with the serial engine (one process) and with the Ray engine (``ray.init`` on
``--cpus`` cores, default all; started once and kept up across sizes, its start-up reported on its
own). Figures:

- speed-up = serial wall / Ray wall for the same N (the ratio is the result: both in one run);
- overhead per task = (Ray wall × cores − the runs' own wall time) / N: the core-seconds a task
  costs beyond its run (scheduling, argument/result transfer, each worker's first model load);
- runs per core-hour for both engines, and each engine's mean run wall time (a run in a Ray worker
  pays that worker's first imports and model load, and shares the cores with the other workers);
- the growth: wall time against N, and the least-squares slope (s per run) and intercept (s).

Absolute figures depend on the machine and its load (this one is shared): read the ratios.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from hil_sim.campaign.engine import run_campaign  # noqa: E402
from hil_sim.campaign.spec import Campaign, FaultSpec, RunSpec  # noqa: E402

KINDS = (("can_frame_loss", 1.0), ("can_delay", 0.05), ("bus_off", 1.0))


def grid(n: int, duration_s: float) -> Campaign:
    """``n`` distinct ev-brake runs, one fault each."""
    runs = []
    for i in range(n):
        kind, magnitude = KINDS[i % len(KINDS)]
        runs.append(RunSpec("ev-brake", (), FaultSpec(kind, 0.8 + 0.1 * (i % 7), 0.5, magnitude), 100 + i, duration_s))
    return Campaign(f"scale-{n}", tuple(runs))


def timed(campaign: Campaign, engine: str, **options) -> dict:
    with tempfile.TemporaryDirectory() as out:
        started = time.perf_counter()
        summary = run_campaign(campaign, out, engine=engine, progress=lambda line: None, **options)
        wall = time.perf_counter() - started
        import pyarrow.parquet as pq

        rows = pq.read_table(summary["table"]).to_pylist()
    return {"wall_s": wall, "run_wall_s": sum(r["wall_s"] for r in rows), "rows": len(rows),
            "passed": sum(r["verdict"] == "pass" for r in rows)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[4, 8, 16])
    ap.add_argument("--duration", type=float, default=3.0, help="simulated seconds per run (default 3)")
    ap.add_argument("--cpus", type=int, default=os.cpu_count(), help="Ray's local CPUs (default every core)")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    import ray

    started = time.perf_counter()
    ray.init(num_cpus=a.cpus, include_dashboard=False, log_to_driver=False)
    init_s = time.perf_counter() - started
    noop = ray.remote(lambda: None)
    ray.get(noop.remote())
    started = time.perf_counter()
    ray.get([noop.remote() for _ in range(200)])
    noop_us = (time.perf_counter() - started) / 200 * 1e6
    rows = []
    try:
        for n in a.sizes:
            campaign = grid(n, a.duration)
            serial = timed(campaign, "serial")
            distributed = timed(campaign, "ray", max_in_flight=2 * a.cpus)
            overhead = (distributed["wall_s"] * a.cpus - distributed["run_wall_s"]) / n
            rows.append({"runs": n, "serial_wall_s": serial["wall_s"], "ray_wall_s": distributed["wall_s"],
                         "speedup": serial["wall_s"] / distributed["wall_s"], "overhead_per_task_s": overhead,
                         "serial_runs_per_core_hour": n / (serial["wall_s"] / 3600),
                         "ray_runs_per_core_hour": n / (distributed["wall_s"] * a.cpus / 3600),
                         "serial_run_mean_s": serial["run_wall_s"] / n, "ray_run_mean_s": distributed["run_wall_s"] / n,
                         "passed": (serial["passed"], distributed["passed"])})
    finally:
        ray.shutdown()
    n = np.array([r["runs"] for r in rows], float)
    fits = {k: np.polyfit(n, [r[k] for r in rows], 1).tolist() if len(rows) > 1 else None
            for k in ("serial_wall_s", "ray_wall_s")}
    print(f"campaign scale: ev-brake runs of {a.duration:g} s simulated, Ray on {a.cpus} CPUs "
          f"(ray.init {init_s:.1f} s, a no-op task {noop_us:.0f} us round trip, 200 in flight)")
    print(f"{'runs':>5} {'serial s':>9} {'ray s':>7} {'speed-up':>8} {'overhead/task s':>15} "
          f"{'runs/core-h serial':>18} {'ray':>6} {'run mean s serial':>17} {'ray':>5}  passed")
    for r in rows:
        print(f"{r['runs']:5d} {r['serial_wall_s']:9.1f} {r['ray_wall_s']:7.1f} {r['speedup']:8.2f} "
              f"{r['overhead_per_task_s']:15.2f} {r['serial_runs_per_core_hour']:18.0f} "
              f"{r['ray_runs_per_core_hour']:6.0f} {r['serial_run_mean_s']:17.2f} {r['ray_run_mean_s']:5.2f}  {r['passed']}")
    for k, fit in fits.items():
        if fit:
            print(f"{k}: {fit[0]:.2f} s per run + {fit[1]:.1f} s")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"cpus": a.cpus, "ray_init_s": init_s, "noop_task_us": noop_us, "rows": rows, "fits": fits},
                      f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
