"""Process bodies for the handoff tests (importable by ``multiprocessing`` spawn children)."""

from __future__ import annotations

import math
import os
import signal
import sys
import time

STRESS_FIELDS = ("i", "neg_i", "scaled", "mixed", "check")


def stress_payload(i: int) -> tuple[float, ...]:
    """Five fields that are all functions of ``i``, plus a checksum field over the other four."""
    a, b, c, d = float(i), -float(i), i * 0.5 + 3.0, float((i * 2654435761) % 1000003)
    return a, b, c, d, a + 2.0 * b + 3.0 * c + 5.0 * d


def stress_writer(name_queue, n_updates: int, start_event, release_event, checksum: bool | None = None) -> None:
    from edge.control.handoff import SlotWriter

    w = SlotWriter(STRESS_FIELDS, label="stress", checksum=checksum)
    name_queue.put(w.name)
    start_event.wait(60)  # a Barrier: passed once every reader is attached and about to read
    write = w.write_values
    t0 = time.perf_counter()
    for i in range(1, n_updates + 1):
        write(stress_payload(i))
    name_queue.put(("done", w.seq, time.perf_counter() - t0))
    release_event.wait(120)  # keep the segment linked until the readers have seen the end
    w.close()


def stress_reader(name: str, n_updates: int, result_queue, start_event) -> None:
    from edge.control.handoff import SlotReader
    from edge.control.handoff.segment import SEQ

    r = SlotReader(name, fields=STRESS_FIELDS)
    peek_seq = SEQ.unpack_from
    buf, off = r._seg.buf, r._off
    start_event.wait(60)
    torn = reads = distinct = 0
    last_seq = 0
    non_monotonic = 0
    last_raw = raw_regressions = 0  # the raw sequence word as stored: it must never go backwards
    deadline = time.monotonic() + 300  # only a guard against a hang: the writer bounds the run (8 s unloaded)
    while last_seq < n_updates and time.monotonic() < deadline:
        raw = peek_seq(buf, off)[0]
        if raw < last_raw:  # e.g. a store that passes through 0 (struct.pack_into zero-fills first)
            raw_regressions += 1
        last_raw = raw
        s = r.read()
        reads += 1
        if s.seq == 0 and last_seq == 0:
            continue
        a, b, c, d, check = s.values
        i = int(a)
        expected = stress_payload(i)
        if s.values != expected or check != a + 2.0 * b + 3.0 * c + 5.0 * d or i != s.seq:
            torn += 1
        if s.seq < last_seq:
            non_monotonic += 1
        if s.seq != last_seq:
            distinct += 1
        last_seq = s.seq
    result_queue.put({"reads": reads, "torn": torn, "distinct": distinct, "last_seq": last_seq,
                      "non_monotonic": non_monotonic, "raw_regressions": raw_regressions, **{f"stats_{k}": v for k, v in r.stats.as_dict().items()}})
    r.close()


RING_SHAPE = (64, 256)  # 16 KiB frames: a copy long enough for writes to overlap it often


def ring_frame(i: int, base):
    """Frame ``i`` of the ring stress: a fixed pattern shifted by ``i`` (mod 256), so a frame mixing two
    writes never matches the pattern of its own sequence number."""
    import numpy as np

    return base + np.uint8(i % 256)


def ring_base():
    import numpy as np

    return (np.arange(RING_SHAPE[0] * RING_SHAPE[1]) % 251).astype(np.uint8).reshape(RING_SHAPE)


def ring_stress_writer(name_queue, n_frames: int, start_event, release_event, checksum: bool | None = None) -> None:
    import numpy as np

    from edge.control.handoff import FrameRingWriter

    base = ring_base()
    frames = [ring_frame(i, base) for i in range(256)]
    w = FrameRingWriter(RING_SHAPE, np.uint8, cells=2, label="ringstress", checksum=checksum)
    name_queue.put(w.name)
    start_event.wait(60)  # a Barrier: passed once every reader is attached and about to read
    t0 = time.perf_counter()
    for i in range(1, n_frames + 1):
        w.write(frames[i % 256], stamp_s=float(i))  # the stamp says which frame it is, too
    name_queue.put(("done", w.seq, time.perf_counter() - t0))
    release_event.wait(120)
    w.close()


def ring_stress_reader(name: str, n_frames: int, result_queue, start_event) -> None:
    import numpy as np

    from edge.control.handoff import FrameRingReader

    base = ring_base()
    r = FrameRingReader(name)
    start_event.wait(60)  # a Barrier shared with the writer
    torn = reads = distinct = non_monotonic = 0
    last_seq = 0
    deadline = time.monotonic() + 300  # a guard against a hang only: the writer bounds the run
    while last_seq < n_frames and time.monotonic() < deadline:
        f = r.latest()
        reads += 1
        if f.seq == last_seq:
            continue
        if f.seq < last_seq:
            non_monotonic += 1
        distinct += 1
        if f.stamp_s != float(f.seq) or not np.array_equal(f.data, ring_frame(f.seq, base)):
            torn += 1
        last_seq = f.seq
    result_queue.put({"reads": reads, "torn": torn, "distinct": distinct, "last_seq": last_seq,
                      "non_monotonic": non_monotonic, **{f"stats_{k}": v for k, v in r.stats.as_dict().items()}})
    r.close()


def paced_writer_main(name: str, period_s: float) -> None:
    """``python -m`` style entry: write a counter into slot ``name`` every ``period_s`` until killed."""
    from edge.control.handoff import SlotWriter

    w = SlotWriter(("angle_rad",), name=name)
    print("ready", flush=True)
    i = 0
    while True:
        i += 1
        w.write_values((math.sin(i * 0.01),))
        time.sleep(period_s)


if __name__ == "__main__":
    if sys.argv[1] == "paced":
        paced_writer_main(sys.argv[2], float(sys.argv[3]))
    elif sys.argv[1] == "create-and-hang":
        # Create a slot, optionally hide it from the resource tracker (as if the tracker died too), hang.
        from multiprocessing import resource_tracker

        from edge.control.handoff import SlotWriter

        w = SlotWriter(("x",), name=sys.argv[2])
        w.write_values((1.0,))
        if sys.argv[3] == "untracked":
            resource_tracker.unregister("/" + w.name, "shared_memory")
        print("ready", flush=True)
        signal.pause()
    elif sys.argv[1] == "attach-and-exit":
        from edge.control.handoff import SlotReader

        r = SlotReader(sys.argv[2])
        print(r.read().values[0], flush=True)
        os._exit(0) if sys.argv[3] == "hard" else None
    elif sys.argv[1] == "attach-then-read":
        # Attach a reader, wait for a line on stdin (the test truncates the segment meanwhile), read twice;
        # the last line printed says what came: "ok", or the project's error class and message.
        from edge.control.handoff import FrameRingReader, SlotReader
        from edge.errors import EdgeError

        reader_class = SlotReader if sys.argv[2] == "slot" else FrameRingReader
        try:
            r = reader_class(sys.argv[3])
            print("attached", flush=True)
            sys.stdin.readline()
            for _ in range(2):
                r.read() if sys.argv[2] == "slot" else r.latest()
            print("ok", flush=True)
        except EdgeError as exc:
            print(f"{type(exc).__name__}: {exc}", flush=True)
    elif sys.argv[1] == "truncate-then-write":
        # A writer whose segment another process cut short: its next write must refuse, not die of SIGBUS.
        import numpy as np

        from edge.control.handoff import FrameRingWriter, SlotWriter
        from edge.errors import EdgeError

        if sys.argv[2] == "slot":
            w = SlotWriter(("a",))
            write = lambda: w.write_values((1.0,))  # noqa: E731
        else:
            w = FrameRingWriter((64, 64, 3), np.uint8)
            write = lambda: w.write(np.zeros((64, 64, 3), np.uint8))  # noqa: E731
        write()
        os.truncate(f"/dev/shm/{w.name}", 0)
        try:
            write()
            print("ok", flush=True)
        except EdgeError as exc:
            print(f"{type(exc).__name__}: {exc}", flush=True)
        w.close()
