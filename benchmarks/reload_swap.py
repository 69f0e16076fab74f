"""Hot reload cost on a running 100 Hz loop: ModelReloader vs the obvious inline reload vs no reload.

One FixedRateLoop on the device clock runs the same control step in three configurations, one after
the other, for several interleaved rounds:

* ``no reload``: the loop infers with one model; ``edge flash`` runs just as often as below, but into
  a directory nobody watches (the same machine load, no reload);
* ``inline``: the step notices the change (the same readlink) and loads the new bundle right there,
  on the control thread — what an app without a reloader would do;
* ``reloader``: the step calls ``ModelReloader.update()``; verification, loading, the interface
  check, warm-up and the probe self-test run on its background thread, the swap is a pointer.

``edge flash`` runs as a separate process (as it does on a robot, behind sshd), alternating two
bundles every ``--interval`` seconds. Per configuration: cycles, overruns (a cycle ending after the
next deadline: a missed deadline), cycle time (the step) p50/p99/p99.9/worst, start lateness (how late
the loop thread woke for its deadline), and the machine's CPU use and the share stolen by the
hypervisor during the run (on a shared VM the noise floor: read the other rows against it). For the
reloader also the swap latency (``update()`` on the cycles that swapped) next to an ordinary
``update()``, the worst cycle and lateness while a candidate was being prepared, the background
steps' durations, and (in --json) for each cycle that started > 5 ms late how many cycles after a swap it came.

    python benchmarks/reload_swap.py                       # ~60 s: 3 configurations x 2 rounds x 6 s
    python benchmarks/reload_swap.py --fifo 50 --threads 1 --rounds 3   # the loop SCHED_FIFO, 1 inference thread
    python benchmarks/reload_swap.py --fifo 50 --worker-rt-priority -1  # without the background thread's RT boost

Absolute figures depend on the machine (this one is shared by several engineers: 2 cores); compare
the configurations with each other, measured side by side in one run.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from edge.clock import MonotonicClock  # noqa: E402
from edge.control import FixedRateLoop, RealtimeOptions  # noqa: E402
from edge.deploy.flash import flash  # noqa: E402
from edge.deploy.reload import ModelReloader  # noqa: E402
from edge.deploy.target import Target  # noqa: E402

PERIOD_S = 0.01


def build_bundles(directory: Path, backend: str) -> list[Path]:
    """Two versions of the test MLP (6 -> 32 -> 2) with probes, as ONNX or as INT8 TFLite + ONNX."""
    import io

    from edge.bundle import write_bundle
    from tests.model_factory import make_mlp, mlp_manifest, mlp_onnx, mlp_tflite

    paths = []
    for seed in (1, 2):
        mlp = make_mlp(seed=seed)
        files = {"model.onnx": mlp_onnx(mlp)}
        if backend == "tflite":
            files["model_int8.tflite"] = mlp_tflite(mlp, int8=True)
        manifest = mlp_manifest(mlp, files)
        manifest["model"]["version"] = f"{seed}.0.0"
        tmp = write_bundle(directory / f"plain{seed}.edgebundle", manifest, files)
        # Expected probe outputs: what each artifact gives through the runtime (as export records them).
        import edge.runtime as rt

        xs = mlp.sample_inputs(8, np.random.default_rng(seed))
        probe = {"inputs/features": xs}
        for art in manifest["artifacts"]:
            with rt.load(tmp, artifact=art["file"]) as m:
                probe[f"outputs/{art['file']}/state"] = np.concatenate([np.asarray(m(x[None])).copy() for x in xs])
        buf = io.BytesIO()
        np.savez(buf, **probe)
        files["probe.npz"] = buf.getvalue()
        manifest["artifacts"].append({"file": "probe.npz", "role": "probe", "format": "npz"})
        manifest["probe"] = {"file": "probe.npz", "samples": 8}
        paths.append(write_bundle(directory / f"v{seed}.edgebundle", manifest, files))
    return paths


class Flasher(threading.Thread):
    """Runs `edge flash` (a subprocess) every ``interval_s``, alternating the bundles; notes when each ended."""

    def __init__(self, target: Path, bundles: list[Path], interval_s: float, start_with: int = 1):
        super().__init__(name="flasher", daemon=True)
        self.target, self.bundles, self.interval_s = target, bundles, interval_s
        self.next = start_with
        self.stop = threading.Event()
        self.done_at: list[float] = []
        self.failures: list[str] = []

    def run(self) -> None:
        env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        while not self.stop.wait(self.interval_s):
            bundle = self.bundles[self.next % len(self.bundles)]
            self.next += 1
            out = subprocess.run([sys.executable, "-m", "edge", "flash", str(bundle), "--target", str(self.target)],
                                 capture_output=True, text=True, env=env)
            if out.returncode != 0:
                self.failures.append(out.stderr.strip()[-300:])
            self.done_at.append(time.monotonic())


def _cpu_times() -> list[int] | None:
    try:
        with open("/proc/stat") as fh:
            return [int(v) for v in fh.readline().split()[1:]]
    except OSError:
        return None


def _busy_and_steal(before: list[int] | None, after: list[int] | None) -> tuple[float, float]:
    """Share of all CPU time that was busy (not idle/iowait) and stolen by the hypervisor, in %."""
    if not before or not after:
        return float("nan"), float("nan")
    d = [a - b for a, b in zip(after, before, strict=True)]
    total = sum(d[:8]) or 1
    return 100.0 * (total - d[3] - d[4]) / total, 100.0 * d[7] / total


def run_config(kind: str, seconds: float, bundles: list[Path], work: Path, interval_s: float, backend: str,
               realtime: RealtimeOptions | None, reloader_options: dict | None = None, num_threads: int | None = None) -> dict:
    import edge.runtime as rt

    watched = work / f"{kind}-target"
    decoy = work / f"{kind}-decoy"
    flash(bundles[0], watched)
    flash(bundles[0], decoy)
    x = (np.zeros((1, 6), np.float32) + 0.3)
    n_max = int(seconds / PERIOD_S) + 100
    exec_s = np.zeros(n_max)
    update_s = np.zeros(n_max)
    late_s = np.zeros(n_max)
    state = np.zeros(n_max, np.int8)  # 0 idle, 1 loading, 2 ready, 3 swapped this cycle
    count = [0]
    clock = MonotonicClock()
    perf = time.perf_counter
    reloader = None
    holder = {}
    target = Target(watched)
    load_kwargs = dict(backend=backend, num_threads=num_threads)

    if kind == "reloader":
        reloader = ModelReloader(watched, clock=clock, poll_interval_s=0.05, **load_kwargs, **(reloader_options or {}))
    else:
        holder["model"] = rt.load(target.current_bundle_path(), **load_kwargs)
        holder["link"] = os.readlink(target.current_link)
        holder["next_poll"] = 0.0
    link_path = target.current_link

    def step(tick) -> None:
        i = count[0]
        t0 = perf()
        if reloader is not None:
            before = reloader.model
            model = reloader.update()
            t1 = perf()
            st = reloader.state
            state[i] = 3 if model is not before else (1 if st == "loading" else 2 if st == "ready" else 0)
        else:
            if kind == "inline" and tick.start_s >= holder["next_poll"]:
                holder["next_poll"] = tick.start_s + 0.05
                link = os.readlink(link_path)
                if link != holder["link"]:  # load right here, on the control thread
                    holder["link"] = link
                    old = holder["model"]
                    holder["model"] = rt.load(os.path.join(os.path.dirname(link_path), link, "bundle.edgebundle"), **load_kwargs)
                    old.close()
                    state[i] = 3
            model = holder["model"]
            t1 = perf()
        model(x)
        t2 = perf()
        if i < n_max:
            late_s[i] = tick.start_s - tick.deadline_s
            update_s[i] = t1 - t0
            exec_s[i] = t2 - t0
            count[0] = i + 1

    flasher = Flasher(decoy if kind == "no reload" else watched, bundles, interval_s)
    loop = FixedRateLoop(PERIOD_S, clock=clock, realtime=realtime, name=f"bench-{kind}", history=n_max)
    flasher.start()
    cpu0 = _cpu_times()
    stats = loop.run(step, duration_s=seconds, handle_signals=False)
    busy_pct, steal_pct = _busy_and_steal(cpu0, _cpu_times())
    flasher.stop.set()
    flasher.join()
    events = list(reloader.events) if reloader is not None else []
    priority_note = reloader.worker_priority_note if reloader is not None else None
    if reloader is not None:
        reloader.close()
    else:
        holder["model"].close()
    n = count[0]
    exec_s, update_s, state, late_s = exec_s[:n], update_s[:n], state[:n], late_s[:n]
    swaps = state == 3
    result = {
        "config": kind, "cycles": stats.cycles, "overruns": stats.overruns, "missed": stats.missed_cycles,
        "flashes": len(flasher.done_at), "flash_failures": flasher.failures, "swaps": int(swaps.sum()),
        "exec_max_ms": float(exec_s.max() * 1e3), "exec_p999_ms": float(np.percentile(exec_s, 99.9) * 1e3),
        "exec_p99_ms": float(np.percentile(exec_s, 99) * 1e3), "exec_p50_ms": float(np.percentile(exec_s, 50) * 1e3),
        "realtime": stats.realtime, "worker_priority": priority_note,
        "machine_busy_pct": busy_pct, "steal_pct": steal_pct, "load_avg_1min": os.getloadavg()[0],
        "late_max_ms": float(late_s.max() * 1e3), "late_p99_ms": float(np.percentile(late_s, 99) * 1e3),
        # a cycle is late by more than its slack when it ends after the next deadline (the loop's overrun)
        "late_cycles_over_5ms": int((late_s > 0.005).sum()),
    }
    if swaps.any():
        result["swap_cycle_exec_max_ms"] = float(exec_s[swaps].max() * 1e3)
        result["swap_update_median_us"] = float(np.median(update_s[swaps]) * 1e6)
        result["swap_update_max_us"] = float(update_s[swaps].max() * 1e6)
    swap_idx = np.flatnonzero(swaps)
    late_idx = np.flatnonzero(late_s > 0.005)
    # For each cycle that started > 5 ms late: how many cycles after the last swap (None: before any swap).
    result["late_cycles_after_swap"] = [int(i - swap_idx[swap_idx <= i][-1]) if (swap_idx <= i).any() else None
                                        for i in late_idx]
    quiet = state == 0
    if quiet.any():
        result["plain_update_median_us"] = float(np.median(update_s[quiet]) * 1e6)
    loading = state == 1
    if loading.any():
        result["loading_cycles"] = int(loading.sum())
        result["loading_exec_max_ms"] = float(exec_s[loading].max() * 1e3)
        result["loading_late_max_ms"] = float(late_s[loading].max() * 1e3)
        result["loading_late_cycles_over_5ms"] = int((late_s[loading] > 0.005).sum())
    prepared = [e.timings_s for e in events if e.kind == "ready" and e.timings_s and e.thread == "edge-model-reload"]
    if prepared:
        result["prepare_ms_median"] = {k: float(np.median([t[k] for t in prepared]) * 1e3) for k in prepared[0]}
        seen = {e.version: e.at_s for e in events if e.kind == "loading"}
        lags = [e.at_s - seen[e.version] for e in events if e.kind == "swapped" and e.version in seen]
        result["change_seen_to_swap_ms_median"] = float(np.median(lags) * 1e3) if lags else None
    return result


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=6.0, help="loop run per configuration per round")
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--interval", type=float, default=1.0, help="seconds between flashes")
    p.add_argument("--backend", choices=("onnx", "tflite"), default="onnx")
    p.add_argument("--fifo", type=int, default=None, help="run the loop SCHED_FIFO at this priority (where permitted)")
    p.add_argument("--worker-rt-priority", type=int, default=1,
                   help="ModelReloader(worker_rt_priority=...); -1 for None (the background thread stays at normal priority)")
    p.add_argument("--threads", type=int, default=None, help="inference threads (default: the backend's)")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    realtime = RealtimeOptions(fifo_priority=args.fifo) if args.fifo else None
    with tempfile.TemporaryDirectory(prefix="edge-reload-bench-") as tmp:
        work = Path(tmp)
        bundles = build_bundles(work, args.backend)
        results: dict[str, list[dict]] = {"no reload": [], "inline": [], "reloader": []}
        for r in range(args.rounds):
            for kind in results:
                rw = work / f"round{r}"
                rw.mkdir(exist_ok=True)
                options = {"worker_rt_priority": None if args.worker_rt_priority < 0 else args.worker_rt_priority}
                results[kind].append(run_config(kind, args.seconds, bundles, rw, args.interval, args.backend, realtime, options, args.threads))
                last = results[kind][-1]
                print(f"round {r + 1} {kind:9s}: {last['cycles']} cycles, {last['swaps']} swaps, overruns {last['overruns']}, "
                      f"worst {last['exec_max_ms']:.2f} ms", file=sys.stderr)
    print(f"\n100 Hz FixedRateLoop, {args.backend} MLP 6-32-2, {args.rounds} x {args.seconds:g} s per configuration, "
          f"a flash every {args.interval:g} s ({results['reloader'][0]['realtime']})\n")
    rows = [("cycles", "cycles", "{:d}"), ("swaps", "swaps", "{:d}"), ("overruns (deadline misses)", "overruns", "{:d}"),
            ("cycle p50 [ms]", "exec_p50_ms", "{:.3f}"), ("cycle p99 [ms]", "exec_p99_ms", "{:.3f}"),
            ("cycle p99.9 [ms]", "exec_p999_ms", "{:.3f}"), ("worst cycle [ms]", "exec_max_ms", "{:.3f}"),
            ("worst swap cycle [ms]", "swap_cycle_exec_max_ms", "{:.3f}"),
            ("start lateness p99 [ms]", "late_p99_ms", "{:.3f}"), ("worst start lateness [ms]", "late_max_ms", "{:.3f}"),
            ("cycles started > 5 ms late", "late_cycles_over_5ms", "{:d}"),
            ("machine CPU busy [%]", "machine_busy_pct", "{:.0f}"), ("CPU stolen by the host [%]", "steal_pct", "{:.1f}")]
    summary = {}
    for kind, runs in results.items():
        agg = {}
        for key in ("cycles", "swaps", "overruns", "late_cycles_over_5ms", "loading_late_cycles_over_5ms", "loading_cycles"):
            agg[key] = int(sum(r.get(key, 0) for r in runs))
        for key in ("exec_p50_ms", "exec_p99_ms", "exec_p999_ms", "late_p99_ms", "machine_busy_pct", "steal_pct"):
            agg[key] = float(np.median([r[key] for r in runs]))
        for key in ("exec_max_ms", "swap_cycle_exec_max_ms", "loading_exec_max_ms", "swap_update_max_us", "late_max_ms",
                    "loading_late_max_ms"):
            vals = [r[key] for r in runs if key in r]
            if vals:
                agg[key] = float(max(vals))
        for key in ("swap_update_median_us", "plain_update_median_us", "change_seen_to_swap_ms_median"):
            vals = [r[key] for r in runs if r.get(key) is not None]
            if vals:
                agg[key] = float(np.median(vals))
        prep = [r["prepare_ms_median"] for r in runs if "prepare_ms_median" in r]
        if prep:
            agg["prepare_ms_median"] = {k: float(np.median([p[k] for p in prep])) for k in prep[0]}
        summary[kind] = agg
    widths = [28, 12, 12, 12]
    print("".join(h.ljust(w) if i == 0 else h.rjust(w) for i, (h, w) in enumerate(zip(["", *results], widths, strict=True))))
    for label, key, fmt in rows:
        cells = [fmt.format(summary[k][key]) if key in summary[k] else "-" for k in results]
        print(label.ljust(widths[0]) + "".join(c.rjust(w) for c, w in zip(cells, widths[1:], strict=True)))
    base = summary["no reload"]
    for kind in ("inline", "reloader"):
        s = summary[kind]
        print(f"\n{kind}: worst cycle {s['exec_max_ms'] / base['exec_max_ms']:.2f}x and p99.9 "
              f"{s['exec_p999_ms'] / base['exec_p999_ms']:.2f}x the no-reload loop's")
    rs = summary["reloader"]
    if "swap_update_median_us" in rs:
        print(f"reloader: update() on a swap cycle {rs['swap_update_median_us']:.1f} us median, {rs['swap_update_max_us']:.1f} us max; "
              f"on other cycles {rs.get('plain_update_median_us', float('nan')):.1f} us median")
    print(f"reloader: background thread {results['reloader'][-1]['worker_priority']}")
    if "loading_exec_max_ms" in rs:
        print(f"reloader: while a candidate was prepared ({rs['loading_cycles']} cycles): worst cycle {rs['loading_exec_max_ms']:.3f} ms, "
              f"worst start lateness {rs['loading_late_max_ms']:.3f} ms, {rs['loading_late_cycles_over_5ms']} started > 5 ms late")
    if "prepare_ms_median" in rs:
        steps = ", ".join(f"{k} {v:.1f}" for k, v in rs["prepare_ms_median"].items())
        print(f"reloader: preparing a candidate (background, ms, median): {steps}; change seen -> swap "
              f"{rs.get('change_seen_to_swap_ms_median', float('nan')):.0f} ms median")
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "summary": summary, "runs": results}, indent=1))


if __name__ == "__main__":
    main()
