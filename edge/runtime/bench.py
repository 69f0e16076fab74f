"""``edge bench``: a bundle's latency against a rate budget, on this device.

Two modes, as TFLite's ``benchmark_model`` has them: *back-to-back* (one call after another, warm
caches, the best case) and *paced* (one call per period at absolute deadlines, as a control loop runs
it; caches go cold between calls, which on a Pi is the honest figure). Each run reports load time,
first inference, warm-up mean, p50/p90/p99/p99.9/max, mean and std, deadline misses and budget use at
the rate, and the process's peak RSS; ``--compare`` runs several backends/precisions in one process
side by side; ``--json`` writes every figure, ``--plot`` a latency histogram and CDF with the budget.

Example::

    edge bench models/roll_sideslip.edgebundle --rate 50 --duration 5 --compare onnx,tflite-fp32,tflite-int8
    edge bench m.edgebundle --mode paced --runs 2000 --json bench.json --plot bench.png --fail-over-budget
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from edge.clock import Clock, MonotonicClock
from edge.errors import EdgeValueError, missing_extra

PERCENTILES = (50.0, 90.0, 99.0, 99.9)


# --------------------------------------------------------------------------------------------------
# Measuring
# --------------------------------------------------------------------------------------------------


@dataclass
class BenchResult:
    """Every figure of one benchmarked configuration. Times in milliseconds unless named ``_s``."""

    name: str
    selection: str
    mode: str
    rate_hz: float
    period_ms: float
    runs: int
    load_time_ms: float
    first_inference_ms: float
    warmup_runs: int
    warmup_mean_ms: float
    mean_ms: float
    std_ms: float
    min_ms: float
    p50_ms: float
    p90_ms: float
    p99_ms: float
    p99_9_ms: float
    max_ms: float
    deadline_misses: int
    miss_rate: float
    budget_use_p99: float
    peak_rss_mb: float | None
    latencies_ms: list[float] = field(repr=False, default_factory=list)

    @property
    def fits(self) -> bool:
        return self.p99_ms <= self.period_ms

    def verdict(self) -> str:
        rate = _fmt_rate(self.rate_hz)
        if self.fits:
            headroom = 100.0 * (1.0 - self.budget_use_p99)
            return (f"fits {rate} with {headroom:.1f} % headroom (p99 {_fmt_ms(self.p99_ms)} of the "
                    f"{_fmt_ms(self.period_ms)} period, {self.deadline_misses} of {self.runs} calls over budget)")
        return (f"does NOT fit {rate}: p99 {_fmt_ms(self.p99_ms)} exceeds the {_fmt_ms(self.period_ms)} period "
                f"({self.deadline_misses} of {self.runs} calls over budget)")

    def to_json(self, include_latencies: bool = True) -> dict[str, Any]:
        data = asdict(self)
        if not include_latencies:
            data.pop("latencies_ms")
        data["fits"] = self.fits
        data["verdict"] = self.verdict()
        return data


def peak_rss_mb() -> float | None:
    """Peak resident set size of this process in MiB (Linux reports KiB, macOS bytes)."""
    try:
        import resource
    except ImportError:  # pragma: no cover - Windows
        return None
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / (1024 * 1024) if sys.platform == "darwin" else peak / 1024


def bench_inputs(model, count: int = 16, seed: int = 0) -> list[tuple[np.ndarray, ...]]:
    """Realistic inputs in physical units: the bundle's probe samples when it has them, else draws
    around each input's normalisation (mean ± std, or inside min..max), else standard normal."""
    rng = np.random.default_rng(seed)
    bundle = getattr(model, "bundle", None)
    probe = bundle.probe() if bundle is not None else None
    sets = []
    for i in range(count):
        arrays = []
        for spec in model.inputs:
            norm = spec.normalisation
            samples = probe.get(f"inputs/{spec.name}") if probe is not None else None
            if samples is not None and (samples.shape == spec.shape or samples.shape[1:] == spec.shape):
                samples = samples.reshape(-1, *spec.shape)
                arrays.append(np.asarray(samples[i % len(samples)], np.float32))
                continue
            z = rng.standard_normal(spec.shape)
            if norm is None:
                x = z
            elif norm.kind == "standard":
                x = np.asarray(norm.offset) + z * np.asarray(norm.scale)
            else:
                x = np.asarray(norm.offset) + rng.uniform(0, 1, spec.shape) * np.asarray(norm.scale)
            arrays.append(x.astype(np.float32))
        sets.append(tuple(arrays))
    return sets


def measure(
    model: Callable[..., Any],
    inputs: Sequence[tuple[np.ndarray, ...]],
    rate_hz: float,
    mode: str = "back-to-back",
    runs: int | None = None,
    duration_s: float | None = None,
    warmup: int = 20,
    clock: Clock | None = None,
    name: str = "model",
    selection: str = "",
    load_time_s: float = float("nan"),
    progress: Callable[[str, int, float], None] | None = None,
) -> BenchResult:
    """Benchmark ``model`` (any callable taking one input tuple's arrays).

    ``mode`` is ``back-to-back`` or ``paced`` (one call per period at absolute deadlines). Stops after
    ``runs`` calls or ``duration_s`` seconds of measuring, whichever is given (``runs`` wins). A
    *deadline miss* is a call whose latency exceeds the period; in paced mode a call that starts late
    because the previous one overran counts the lateness too, as a control loop would see it.
    """
    duration_s = _checked_stop(rate_hz, mode, runs, duration_s)
    clock = clock or MonotonicClock()
    first_s, warm = _warm_up(model, inputs, warmup, clock.now)
    period_s = 1.0 / rate_hz
    latencies, misses = _timed_calls(model, inputs, period_s, mode, runs, duration_s, clock, name, progress)
    return _result(latencies, misses, first_s, warm, warmup, rate_hz, period_s, mode, name, selection, load_time_s)


def _checked_stop(rate_hz: float, mode: str, runs: int | None, duration_s: float | None) -> float | None:
    """Validate :func:`measure`'s arguments; returns ``duration_s`` (5 s when neither it nor ``runs`` is given)."""
    if not rate_hz > 0:
        raise EdgeValueError(f"rate: expected a positive rate in Hz, got {rate_hz}")
    if mode not in ("back-to-back", "paced"):
        raise EdgeValueError(f"mode: expected 'back-to-back' or 'paced', got {mode!r}")
    if runs is None and duration_s is None:
        duration_s = 5.0
    if runs is not None and runs < 1:
        raise EdgeValueError(f"runs: expected >= 1, got {runs}")
    return duration_s


def _warm_up(model: Callable[..., Any], inputs: Sequence[tuple[np.ndarray, ...]], warmup: int,
             now: Callable[[], float]) -> tuple[float, list[float]]:
    """The first call's latency and ``warmup`` more (seconds), before anything is measured."""
    t = now()
    model(*inputs[0])
    first_s = now() - t
    warm = []
    for i in range(warmup):
        t = now()
        model(*inputs[i % len(inputs)])
        warm.append(now() - t)
    return first_s, warm


def _timed_calls(model: Callable[..., Any], inputs: Sequence[tuple[np.ndarray, ...]], period_s: float, mode: str,
                 runs: int | None, duration_s: float | None, clock: Clock, name: str,
                 progress: Callable[[str, int, float], None] | None) -> tuple[list[float], int]:
    """The measured calls: their latencies (seconds) and how many missed the period's deadline."""
    now = clock.now
    n_inputs = len(inputs)
    latencies: list[float] = []
    misses = 0
    start = now()
    deadline = start
    last_report = start
    i = 0
    while True:
        if runs is not None:
            if i >= runs:
                break
        elif now() - start >= duration_s:
            break
        if mode == "paced":
            clock.sleep_until(deadline)
            released = deadline
        t = now()
        model(*inputs[i % n_inputs])
        done = now()
        latency = done - t
        latencies.append(latency)
        if mode == "paced":
            if done - released > period_s:
                misses += 1
            deadline += period_s
            if deadline < done:  # skip the periods an overrun consumed, as a fixed-rate loop does
                deadline += math.ceil((done - deadline) / period_s) * period_s
        elif latency > period_s:
            misses += 1
        i += 1
        if progress is not None and done - last_report >= 0.5:
            last_report = done
            progress(name, i, done - start)
    return latencies, misses


def _result(latencies: list[float], misses: int, first_s: float, warm: list[float], warmup: int, rate_hz: float,
            period_s: float, mode: str, name: str, selection: str, load_time_s: float) -> BenchResult:
    """The figures of the measured latencies (seconds), in milliseconds."""
    lat_ms = np.asarray(latencies) * 1e3
    pct = np.percentile(lat_ms, PERCENTILES)
    period_ms = period_s * 1e3
    return BenchResult(
        name=name, selection=selection, mode=mode, rate_hz=float(rate_hz), period_ms=period_ms, runs=len(latencies),
        load_time_ms=load_time_s * 1e3, first_inference_ms=first_s * 1e3, warmup_runs=warmup,
        warmup_mean_ms=float(np.mean(warm) * 1e3) if warm else float("nan"),
        mean_ms=float(lat_ms.mean()), std_ms=float(lat_ms.std()), min_ms=float(lat_ms.min()),
        p50_ms=float(pct[0]), p90_ms=float(pct[1]), p99_ms=float(pct[2]), p99_9_ms=float(pct[3]),
        max_ms=float(lat_ms.max()), deadline_misses=misses, miss_rate=misses / len(latencies),
        budget_use_p99=float(pct[2]) / period_ms, peak_rss_mb=peak_rss_mb(), latencies_ms=lat_ms.tolist(),
    )


# --------------------------------------------------------------------------------------------------
# Reporting
# --------------------------------------------------------------------------------------------------


def _fmt_ms(ms: float) -> str:
    if not math.isfinite(ms):
        return "-"
    if ms < 1.0:
        return f"{ms * 1e3:.0f} µs"
    return f"{ms:.2f} ms"


def _fmt_rate(rate_hz: float) -> str:
    return f"{rate_hz:g} Hz"


ROWS = [
    ("load", "load_time_ms"), ("first inference", "first_inference_ms"), ("warm-up mean", "warmup_mean_ms"),
    ("mean", "mean_ms"), ("std", "std_ms"), ("p50", "p50_ms"), ("p90", "p90_ms"), ("p99", "p99_ms"),
    ("p99.9", "p99_9_ms"), ("max", "max_ms"),
]


def format_table(results: Sequence[BenchResult], extra_rows: Sequence[Sequence[str]] = ()) -> str:
    """The side-by-side table ``edge bench`` prints; with several results a ratio row against the first.
    ``extra_rows``: more rows, a label and a cell per result (``--target-isa``'s guest counts)."""
    headers = ["", *(r.name for r in results)]
    rows: list[list[str]] = []
    for label, key in ROWS:
        rows.append([label, *(_fmt_ms(getattr(r, key)) for r in results)])
    rows.append(["runs", *(str(r.runs) for r in results)])
    rows.append(["deadline misses", *(f"{r.deadline_misses} ({100 * r.miss_rate:.1f} %)" for r in results)])
    rows.append(["budget use (p99)", *(f"{100 * r.budget_use_p99:.1f} %" for r in results)])
    rows.append(["peak RSS", *(f"{r.peak_rss_mb:.0f} MiB" if r.peak_rss_mb else "-" for r in results)])
    if len(results) > 1:
        base = results[0]
        rows.append([f"p50 / {base.name}", *(f"{r.p50_ms / base.p50_ms:.2f}x" for r in results)])
        rows.append([f"p99 / {base.name}", *(f"{r.p99_ms / base.p99_ms:.2f}x" for r in results)])
    rows.extend(list(row) for row in extra_rows)
    widths = [max(len(str(row[i])) for row in [headers, *rows]) for i in range(len(headers))]
    lines = ["  ".join(h.ljust(w) if i == 0 else h.rjust(w) for i, (h, w) in enumerate(zip(headers, widths, strict=True)))]
    lines.append("  ".join("-" * w for w in widths))
    for row in rows:
        lines.append("  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths, strict=True))))
    return "\n".join(lines)


def plot(results: Sequence[BenchResult], path: str | os.PathLike, title: str = "") -> Path:
    """Latency histogram and CDF per result, with the budget (period) line."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:
        raise missing_extra("Plotting (matplotlib)", "plot", exc) from exc
    fig, (ax_h, ax_c) = plt.subplots(1, 2, figsize=(11, 4.2))
    period = results[0].period_ms
    upper = max(max(np.percentile(r.latencies_ms, 99.9) for r in results) * 1.2, 1e-3)
    bins = np.linspace(0, upper, 80)
    for r in results:
        lat = np.asarray(r.latencies_ms)
        ax_h.hist(np.clip(lat, 0, upper), bins=bins, histtype="step", linewidth=1.4, label=f"{r.name} (p50 {_fmt_ms(r.p50_ms)})")
        xs = np.sort(lat)
        ax_c.plot(xs, np.arange(1, len(xs) + 1) / len(xs), label=r.name)
    budget_label = f"budget {_fmt_ms(period)} ({_fmt_rate(results[0].rate_hz)})"
    if period <= upper * 1.5:  # on the linear histogram only when it does not squash the distribution
        ax_h.axvline(period, color="red", linestyle="--", label=budget_label)
    ax_c.axvline(period, color="red", linestyle="--", label=budget_label)  # the log axis always has room
    for ax in (ax_h, ax_c):
        ax.set_xlabel("latency [ms]")
        ax.grid(alpha=0.3)
    ax_h.set_ylabel("calls")
    ax_h.legend(fontsize=8)
    ax_c.set_ylabel("fraction of calls ≤ latency")
    ax_c.set_xscale("log")
    ax_c.legend(fontsize=8, loc="lower right")
    fig.suptitle(title or f"edge bench, {results[0].mode}, budget {_fmt_ms(period)}")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def environment() -> dict[str, Any]:
    from edge import __version__
    from edge.runtime.backends import available_backends

    info = {
        "edge": __version__, "python": platform.python_version(), "numpy": np.__version__,
        "machine": platform.machine(), "system": platform.platform(), "cpu_count": os.cpu_count(),
        "backends": available_backends(),
    }
    model_path = Path("/proc/device-tree/model")
    if model_path.exists():
        info["device_model"] = model_path.read_bytes().rstrip(b"\x00").decode(errors="replace")
    return info


# --------------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------------


def parse_variant(text: str) -> tuple[str, str | None]:
    """``onnx`` / ``onnx-int8`` / ``tflite`` / ``tflite-fp32`` / ``tflite-int8`` / ``edgetpu`` / ``auto``."""
    from edge.runtime.loader import BACKEND_CHOICES, split_backend

    try:
        backend, precision = split_backend(text)
    except ValueError:
        backend = None
    if backend not in BACKEND_CHOICES:
        raise EdgeValueError(
            f"--compare: expected entries like auto, onnx, onnx-int8, tflite-fp32, tflite-int8, edgetpu; got {text!r}"
        )
    return backend, precision


def add_arguments(p: argparse.ArgumentParser) -> None:
    from edge.cli.arguments import BACKEND_HELP, backend_name, positive_hz, positive_seconds

    p.add_argument("bundle", help="an .edgebundle (or a bare .onnx/.tflite)")
    p.add_argument("--backend", default="auto", type=backend_name, help=BACKEND_HELP)
    p.add_argument("--precision", choices=("fp32", "int8"), default=None, help="artifact precision (default: per backend)")
    p.add_argument("--rate", type=positive_hz, default=None, help="rate budget in Hz (default: the bundle's rate, else 100)")
    p.add_argument("--mode", choices=("back-to-back", "paced"), default="back-to-back",
                   help="back-to-back calls, or one call per period as a control loop makes them")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--duration", type=positive_seconds, default=None, help="seconds of measuring per configuration (default 5)")
    g.add_argument("--runs", type=int, default=None, help="number of measured calls per configuration")
    p.add_argument("--warmup", type=int, default=20, help="warm-up calls before measuring (default 20)")
    p.add_argument("--threads", type=int, default=None, help="inference threads (default: backend's)")
    p.add_argument("--compare", default=None, help="comma list run side by side, e.g. onnx,tflite-fp32,tflite-int8")
    p.add_argument("--json", dest="json_path", default=None, help="write every figure to this JSON file")
    p.add_argument("--plot", dest="plot_path", default=None, help="write a latency histogram/CDF PNG")
    p.add_argument("--fail-over-budget", action="store_true", help="exit 3 when any p99 exceeds the period")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    p.add_argument("--target-isa", default=None, metavar="CPUS",
                   help="also count guest instructions per call on emulated Pi CPUs, e.g. cortex-a72,cortex-a76 "
                        "(QEMU user mode, see edge.runtime.target_isa)")


def run(args: argparse.Namespace) -> int:
    import edge.runtime as rt

    variants = [parse_variant(v) for v in args.compare.split(",")] if args.compare else [(args.backend, args.precision)]
    models = []
    for backend, precision in variants:
        model = rt.load(args.bundle, backend=backend, precision=precision, num_threads=args.threads)
        label = f"{model.selection.backend}-{model.selection.precision or 'native'}"
        if backend == "auto":
            label = f"auto:{label}"
        models.append((label, model))
    rate = args.rate if args.rate is not None else (models[0][1].rate_hz or 100.0)
    duration = args.duration if (args.duration is not None or args.runs is not None) else 5.0
    show = not args.quiet and sys.stderr.isatty()

    def progress(name: str, calls: int, elapsed_s: float) -> None:
        if show:
            total = f"/{duration:.0f} s" if args.runs is None else f", {calls}/{args.runs} calls"
            sys.stderr.write(f"\r  {name}: {elapsed_s:5.1f} s{total}, {calls} calls ")
            sys.stderr.flush()

    name0 = models[0][1].manifest.name if models[0][1].manifest else Path(args.bundle).name
    print(f"edge bench {name0}: {args.mode}, budget {_fmt_ms(1e3 / rate)} ({_fmt_rate(rate)})"
          + (f", {args.runs} runs" if args.runs else f", {duration:g} s") + " per configuration")
    results = []
    for label, model in models:
        print(f"  {label}: {model.selection}")
        inputs = bench_inputs(model)
        result = measure(model, inputs, rate, mode=args.mode, runs=args.runs, duration_s=None if args.runs else duration,
                         warmup=args.warmup, name=label, selection=str(model.selection),
                         load_time_s=model.load_time_s, progress=progress)
        if show:
            sys.stderr.write("\r" + " " * 70 + "\r")
        results.append(result)
    isa_rows, isa_counts = _target_isa(args, models)
    print()
    print(format_table(results, isa_rows))
    print()
    for r in results:
        print(f"{r.name}: {r.verdict()}")
    if args.json_path:
        payload = {"bundle": str(args.bundle), "environment": environment(), "results": [r.to_json() for r in results]}
        if isa_counts:
            payload["target_isa"] = isa_counts
        Path(args.json_path).write_text(json.dumps(payload, indent=1))
        print(f"wrote {args.json_path}")
    if args.plot_path:
        print(f"wrote {plot(results, args.plot_path, title=f'edge bench {name0}')}")
    for _, model in models:
        model.close()
    if args.fail_over_budget and not all(r.fits for r in results):
        return 3
    return 0


def _target_isa(args: argparse.Namespace, models: list) -> tuple[list[list[str]], dict]:
    """``--target-isa``: the table's guest-instruction rows and the counts (nothing without the option)."""
    if not getattr(args, "target_isa", None):
        return [], {}
    from edge.runtime.target_isa import bench_rows

    print(f"  counting guest instructions on {args.target_isa} (emulated, one thread)")
    artifacts = [model.artifact.file if model.artifact is not None else "" for _, model in models]
    return bench_rows(args.bundle, artifacts, args.target_isa.split(","))
