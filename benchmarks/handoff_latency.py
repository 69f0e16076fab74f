"""Handoff latency and throughput between processes: the seqlock slot vs multiprocessing.Queue and Pipe.

Latency is write-to-visible: the writer process stamps ``time.monotonic()`` (a clock every process on
the machine shares) and publishes; the reader process notes ``time.monotonic()`` when it first sees
that value. The slot reader polls, with ``read()`` (the control loop's call) or ``read_new()`` (a
sequence peek first; it polls the cache line harder, which slows the writer's stores, so it is not
faster here); Queue and Pipe readers block in ``get()``/``recv()``, their natural use. The writer
waits 0.5-1.5 ms (random; ``--interval-ms LO HI`` to change it, e.g. ``8 12`` for the 100 Hz an
inference process publishes at) between writes, so each write is measured alone, not queued behind
the previous one, in one of two ways (``--writer``, both by default):

* ``sleep``: ``MonotonicClock.sleep_until`` (sleep, then spin the last 0.3 ms). On a virtual machine
  a process that slept runs its next few microseconds of code several times slower (caches cold
  after the vCPU halted: one 8-byte ``pack_into`` measured 5 us instead of 0.1 us), and that lands
  in the write.
* ``busy``: computes (small float32 matrix products, releasing the GIL as numpy does) until the
  deadline, as an inference process is busy right up to the moment its result is ready.

On this project's CI VM (2 vCPUs of a shared KVM host) a process spinning on the other vCPU slows
the writer's own code whether or not it touches the slot: one cold ``write_values`` after 10 ms of
compute took 2.6 us (p50) with the other vCPU idle, 6.3 us beside a spinning process that never
reads the slot, 7.0 us beside the polling reader. The polling reader the measurement needs therefore
costs the slot's writer a factor of ~2.5 here; a Pi's cores do not share execution resources.

Queue's feeder thread gets the GIL right after ``put`` in both (sleeping, or numpy releasing it).
Writer and reader are pinned to different CPUs when there are two (``--no-pin`` to turn it off).

``same stores inlined`` is the slot's protocol (three stores; peek, copy, re-check) written out in
the benchmark loop with no method call, check or Sample: the floor of this design in CPython, which
tells the API's own cost from the protocol's.

Throughput: the writer publishes as fast as it can for a fixed count. For Queue/Pipe every message
is delivered; the slot keeps only the latest value by design, so its figure is updates published per
second while a reader polls it concurrently.

    python benchmarks/handoff_latency.py            # ~10 s; prints a table and the ratios
    python benchmarks/handoff_latency.py --samples 5000 --throughput 200000
    python benchmarks/handoff_latency.py --fifo 20   # all processes SCHED_FIFO, where permitted
    python benchmarks/handoff_latency.py --writer busy
    python benchmarks/handoff_latency.py --writer busy --interval-ms 8 12 --samples 800   # at 100 Hz
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import random
import struct
import time

import numpy as np


def _pin(cpu: int | None, fifo: int | None = None) -> None:
    if cpu is not None and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {cpu})
    if fifo is not None:
        from edge.control.realtime import RealtimeOptions, apply_realtime

        apply_realtime(RealtimeOptions(fifo_priority=fifo))


def _pacer(writer_mode: str):
    """A function that returns at a deadline: sleeping (then spinning) or computing until then."""
    if writer_mode == "sleep":
        from edge.clock import MonotonicClock

        return MonotonicClock().sleep_until  # sleeps, then spins the last 0.3 ms
    a = np.random.default_rng(0).random((48, 48), dtype=np.float32)
    out = np.empty_like(a)

    def compute_until(deadline_s: float) -> None:
        while time.monotonic() < deadline_s:
            np.matmul(a, a, out=out)  # ~10 us of work per call here: the "inference" in progress

    return compute_until


def _released(ready, go) -> float:
    """Say this end is ready, wait (at most 60 s) for the start, and return the start's perf_counter (s)."""
    ready.set()
    go.wait(60)
    return time.perf_counter()


def _writer(kind: str, chan, ready, go, n: int, paced: bool, seed: int, cpu: int | None, fifo: int | None,
            writer_mode: str = "sleep", interval_s: tuple[float, float] = (0.0005, 0.0015)) -> None:
    _pin(cpu, fifo)
    rng = random.Random(seed)
    lo_s, hi_s = interval_s
    wait_until = _pacer(writer_mode)

    def pause() -> None:  # before each paced write: a random interval in [lo_s, hi_s]
        wait_until(time.monotonic() + rng.uniform(lo_s, hi_s))

    if kind in ("slot", "inline"):
        from edge.control.handoff import SlotWriter

        w = SlotWriter(("value",), label="bench", checksum=None if kind == "slot" else False)
        chan.put(w.name)
        buf, seq_sl, body_sl, body, seq_word = w._seg.buf, w._seq_slice, w._body_slice, w._body, struct.Struct("<Q")
        t0 = _released(ready, go)
        for i in range(1, n + 1):
            if paced:
                pause()
            if kind == "slot":
                w.write_values((float(i),), stamp_s=time.monotonic())
            else:  # the same three stores with no method call or checks: this design's floor in CPython
                packed = body.pack(time.monotonic(), float(i))
                buf[seq_sl] = seq_word.pack(2 * i - 1)
                buf[body_sl] = packed
                buf[seq_sl] = seq_word.pack(2 * i)
        elapsed = time.perf_counter() - t0
        chan.put(elapsed)
        time.sleep(1.0)  # let the reader see the last value before the segment goes
        w.close()
        return
    send = chan.put if kind == "queue" else chan.send
    t0 = _released(ready, go)
    for i in range(1, n + 1):
        if paced:
            pause()
        send((i, time.monotonic()))
    if kind == "queue":
        chan.put(("elapsed", time.perf_counter() - t0))
    else:
        chan.send(("elapsed", time.perf_counter() - t0))
    time.sleep(0.5)


WRITER_CPU: int | None = None
FIFO: int | None = None
WRITER_MODE = "sleep"
INTERVAL_S = (0.0005, 0.0015)


def run_slot(n: int, paced: bool, ctx, poll: str = "read_new") -> dict:
    from edge.control.handoff import SlotReader

    q, ready, go = ctx.Queue(), ctx.Event(), ctx.Event()
    kind = "inline" if poll == "inline" else "slot"
    p = ctx.Process(target=_writer, args=(kind, q, ready, go, n, paced, 1, WRITER_CPU, FIFO, WRITER_MODE, INTERVAL_S))
    p.start()
    name = q.get(timeout=60)
    ready.wait(60)
    r = SlotReader(name)
    lat = []
    seen = 0
    reads = 0
    read, read_new = r.read, r.read_new
    buf, off, cell_sl, value = r._seg.buf, r._off, r._body_slice, r._body
    peek = struct.Struct("<Q").unpack_from
    go.set()
    t0 = time.perf_counter()
    deadline = time.monotonic() + 120
    while seen < n and time.monotonic() < deadline:
        if poll == "inline":  # read(), inlined: peek, copy, re-check, unpack
            raw = peek(buf, off)[0]
            if raw >> 1 == seen or raw & 1:
                continue
            cell = buf[cell_sl].tobytes()
            if peek(buf, off)[0] != raw:
                continue
            stamp, _v = value.unpack_from(cell, 8)
            reads += 1
            if paced:
                lat.append(time.monotonic() - stamp)
            seen = raw >> 1
            continue
        if poll == "read_new":
            s = read_new(seen)  # cheap sequence check first, full seqlock read when it moved
            if s is None:
                continue
        else:
            s = read()  # a full consistent read every time
        reads += 1
        if s.seq != seen:
            if paced:
                lat.append(time.monotonic() - s.stamp_s)
            seen = s.seq
    wall = time.perf_counter() - t0
    write_s = q.get(timeout=60)
    r.close()
    p.join(10)
    return {"lat": np.array(lat), "rate": n / write_s, "reads_per_s": reads / wall}


def run_msg(kind: str, n: int, paced: bool, ctx) -> dict:
    ready, go = ctx.Event(), ctx.Event()
    if kind == "queue":
        chan = ctx.Queue()
        recv = chan.get
        wchan = chan
    else:
        recv_end, send_end = ctx.Pipe(duplex=False)
        recv = recv_end.recv
        wchan = send_end
    p = ctx.Process(target=_writer, args=(kind, wchan, ready, go, n, paced, 1, WRITER_CPU, FIFO, WRITER_MODE, INTERVAL_S))
    p.start()
    ready.wait(60)
    lat = []
    go.set()
    t0 = time.perf_counter()
    got = 0
    while got < n:
        i, t = recv()
        lat.append(time.monotonic() - t)
        got += 1
    wall = time.perf_counter() - t0
    _tag, _elapsed = recv()
    p.join(10)
    return {"lat": np.array(lat), "rate": n / wall}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--samples", type=int, default=2000, help="paced writes per transport for latency")
    ap.add_argument("--throughput", type=int, default=100_000, help="unpaced writes per transport for throughput")
    ap.add_argument("--no-pin", action="store_true", help="do not pin writer and reader to different CPUs")
    ap.add_argument("--fifo", type=int, default=None, metavar="PRIORITY",
                    help="run writer and reader of every transport under SCHED_FIFO (as the control process would)")
    ap.add_argument("--writer", choices=("sleep", "busy", "both"), default="both",
                    help="what the writer does between writes: sleep, or compute as an inference process does")
    ap.add_argument("--interval-ms", type=float, nargs=2, default=(0.5, 1.5), metavar=("LO", "HI"),
                    help="the paced writer's wait before each write, drawn uniformly from LO..HI ms")
    args = ap.parse_args(argv)
    global WRITER_CPU, FIFO, WRITER_MODE, INTERVAL_S
    lo_ms, hi_ms = args.interval_ms
    if not 0 < lo_ms <= hi_ms:
        ap.error(f"--interval-ms needs 0 < LO <= HI, got {lo_ms} {hi_ms}")
    INTERVAL_S = (lo_ms / 1e3, hi_ms / 1e3)
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    if args.fifo is not None:
        from edge.control.realtime import RealtimeOptions, apply_realtime

        report = apply_realtime(RealtimeOptions(fifo_priority=args.fifo))
        if report.refused:
            print(f"--fifo ignored: {report.refused[0]}")
        else:
            FIFO = args.fifo
    if not args.no_pin and len(cpus) >= 2:
        # Writer and reader on different cores, as inference and control run on a Pi.
        WRITER_CPU = cpus[0]
        _pin(cpus[1])
    ctx = mp.get_context("spawn")
    runs = {
        "slot_read": lambda n, paced: run_slot(n, paced, ctx, "read"),
        "slot": lambda n, paced: run_slot(n, paced, ctx, "read_new"),
        "slot_inline": lambda n, paced: run_slot(n, paced, ctx, "inline"),
        "queue": lambda n, paced: run_msg("queue", n, paced, ctx),
        "pipe": lambda n, paced: run_msg("pipe", n, paced, ctx),
    }
    labels = {"slot": "seqlock slot (read_new)", "slot_read": "seqlock slot (read)", "slot_inline": "same stores inlined",
              "queue": "mp.Queue (get)", "pipe": "mp.Pipe (recv)"}
    verdicts = []
    for mode in (("sleep", "busy") if args.writer == "both" else (args.writer,)):
        WRITER_MODE = mode
        res = {}
        for kind, fn in runs.items():
            lat = fn(args.samples, True)
            thr = fn(args.throughput, False) if kind not in ("slot", "slot_inline") else {"rate": float("nan")}
            res[kind] = {"p50": np.percentile(lat["lat"], 50), "p99": np.percentile(lat["lat"], 99),
                         "max": lat["lat"].max(), "rate": thr["rate"], "n": lat["lat"].size}
        print(f"\nhandoff between two processes, writer {mode!r} for {lo_ms:g}-{hi_ms:g} ms between writes: "
              f"{args.samples} paced writes (latency), "
              f"{args.throughput} unpaced (throughput)"
              + (f"; writer on CPU {WRITER_CPU}, reader on CPU {cpus[1]}" if WRITER_CPU is not None else "; not pinned")
              + (f"; SCHED_FIFO {FIFO}" if FIFO is not None else "; normal priority"))
        print(f"{'transport':<26}{'p50 us':>10}{'p99 us':>10}{'max us':>10}{'writes/s':>14}")
        for kind, v in res.items():
            rate = "" if v["rate"] != v["rate"] else f"{v['rate']:,.0f}"
            print(f"{labels[kind]:<26}{v['p50'] * 1e6:>10.1f}{v['p99'] * 1e6:>10.1f}{v['max'] * 1e6:>10.1f}{rate:>14}")
        print("ratios (alternative / slot; > 1 means the slot is better):")
        for slot_kind in ("slot_read", "slot", "slot_inline"):
            s = res[slot_kind]
            for kind in ("queue", "pipe"):
                v = res[kind]
                thr = f"   throughput {s['rate'] / v['rate']:6.1f}x" if s["rate"] == s["rate"] else ""
                print(f"  {kind:<6} vs {labels[slot_kind]:<24} p50 {v['p50'] / s['p50']:6.1f}x   p99 {v['p99'] / s['p99']:6.1f}x{thr}")
        s = res["slot_read"]
        p50x, p99x = res["queue"]["p50"] / s["p50"], res["queue"]["p99"] / s["p99"]
        if res["queue"]["p50"] > 0.010:
            # A SCHED_FIFO writer that never sleeps keeps Queue's feeder thread (same policy, same CPU)
            # from running until it blocks: a real hazard of Queue in a real-time process, not a latency.
            verdicts.append(f"writer {mode!r}: Queue starved (p50 {res['queue']['p50'] * 1e3:.0f} ms: its feeder thread "
                            "cannot run beside a busy SCHED_FIFO writer on one CPU); no latency comparison")
        else:
            verdicts.append(f"writer {mode!r}: p50 {p50x:.1f}x, p99 {p99x:.1f}x -> {'met' if p50x >= 20 and p99x >= 20 else 'NOT met'}")
    print("\ntarget (>= 20x lower p50 and p99 than Queue, polling read()):\n  " + "\n  ".join(verdicts))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
