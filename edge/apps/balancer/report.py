"""The latency budget: each pipeline stage's p50/p99 over the frames the control role used, as rows and as text."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from edge.apps.balancer.telemetry import Telemetry

__all__ = ["LATENCY_STAGES", "latency_budget", "format_latency_table"]

#: (row label, frame field, kind): the pipeline's stages in order.
LATENCY_STAGES = (
    ("camera capture (exposure → frame in hand)", "capture_wait_s", "clock"),
    ("preprocess (crop, resize, normalise)", "preprocess_s", "cpu"),
    ("inference (model call)", "inference_s", "cpu"),
    ("frame → angle in the slot (the three above + write)", "frame_to_slot_s", "clock"),
    ("slot (write → control reads it)", "handoff_s", "clock"),
    ("control (slot read, encoders, estimator, cascade)", "control_s", "cpu"),
    ("PWM (driver sets the pins)", "pwm_cpu_s", "cpu"),
    ("frame → PWM, end to end", "frame_to_pwm_s", "clock"),
)


def latency_budget(telemetry: Telemetry) -> list[dict[str, Any]]:
    """p50/p99 of each pipeline stage over the frames the control role used, in seconds."""
    rows = []
    for label, name, kind in LATENCY_STAGES:
        if name == "control_s":
            data = telemetry.frames("read_cpu_s") + telemetry.frames("control_cpu_s")
        else:
            data = telemetry.frames(name)
        data = data[np.isfinite(data)]
        if data.size == 0:
            rows.append({"stage": label, "kind": kind, "n": 0, "p50_s": math.nan, "p99_s": math.nan})
            continue
        rows.append({"stage": label, "kind": kind, "n": int(data.size),
                     "p50_s": float(np.percentile(data, 50)), "p99_s": float(np.percentile(data, 99))})
    return rows


def format_latency_table(rows: list[dict[str, Any]], period_s: float, clock_note: str = "") -> str:
    """The budget as a text table against the control period. The ``cpu`` stages are each stage's
    wall-clock execution time (``time.perf_counter``) on this CPU; the ``clock`` stages are read off
    the run's clock, which ``clock_note`` names (in lockstep a simulated one)."""
    width = max(len(r["stage"]) for r in rows)
    lines = [f"{'stage'.ljust(width)}  {'p50 ms':>8}  {'p99 ms':>8}  {'p99 / period':>12}  measured on",
             f"{'-' * width}  {'-' * 8}  {'-' * 8}  {'-' * 12}  -----------"]
    for r in rows:
        kind = "wall-clock exec (this CPU)" if r["kind"] == "cpu" else (clock_note or "clock")
        share = f"{100 * r['p99_s'] / period_s:11.1f}%" if math.isfinite(r["p99_s"]) else f"{'-':>12}"
        lines.append(f"{r['stage'].ljust(width)}  {1e3 * r['p50_s']:8.3f}  {1e3 * r['p99_s']:8.3f}  {share}  {kind}")
    lines.append(f"(control period {1e3 * period_s:.1f} ms)")
    return "\n".join(lines)
