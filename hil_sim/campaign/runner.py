"""One campaign run: its ``edge run APP --sim`` argv parsed by the ``edge`` command's own parser, run
through the same code (:meth:`edge.cli.can_cmd.CanCommand.simulate`,
:func:`edge.cli.balancer_cmd.simulate`), judged by :mod:`~hil_sim.campaign.criteria`, as one table row.

A run never raises: an exception is the verdict ``no_exception`` with its text in ``error``.
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import io
import json
import math
import os
import platform
import time
import traceback
from contextlib import redirect_stdout
from pathlib import Path
from typing import Any

from hil_sim.campaign import criteria
from hil_sim.campaign.spec import RunSpec

REPO = Path(__file__).resolve().parents[2]


@functools.lru_cache(maxsize=1)
def _parser() -> argparse.ArgumentParser:
    from edge.cli import run_cmd

    parser = argparse.ArgumentParser(prog="edge run")
    run_cmd.add_arguments(parser)
    return parser


@functools.lru_cache(maxsize=None)
def bundle_sha256(path: str) -> str:
    """The bundle file's SHA-256 (hex), "" when there is no such file (a directory: hashed by name only)."""
    p = Path(path) if Path(path).is_absolute() else REPO / path
    if not p.is_file():
        return ""
    digest = hashlib.sha256()
    with open(p, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _bundle_of(args: argparse.Namespace) -> str:
    if args.app == "balancer":
        from edge.apps.balancer import default_bundle_path

        return str(args.bundle or default_bundle_path())
    return str(args.bundle)


@functools.lru_cache(maxsize=1)
def _versions() -> dict[str, str]:
    import numpy

    import edge

    return {"edge_version": getattr(edge, "__version__", ""), "numpy_version": numpy.__version__,
            "python_version": platform.python_version()}


def execute(run: RunSpec, campaign: str = "") -> dict[str, Any]:
    """Run ``run`` and judge it: the row of the campaign's table (see :func:`row_schema`)."""
    from edge.cli.run_cmd import APPS, app_command

    started = time.perf_counter()
    judged: dict[str, Any] = {"failed": ["no_exception"], "metrics": {}}
    error = ""
    bundle = ""
    try:
        args = _parser().parse_args(run.argv())
        args.progress_every = 0.0          # the campaign shows its own progress
        bundle = _bundle_of(args)
        command = app_command(APPS[run.app][0])
        with redirect_stdout(io.StringIO()):
            if run.app == "balancer":
                judged = command.simulate(args, lambda rig, run_: criteria.judge_balancer(run, rig, run_))
            else:
                judged = command.simulate(args, lambda rig, result: criteria.judge_can(run, rig, result))
    except Exception as exc:  # noqa: BLE001 - any exception is the run's verdict, recorded, never lost
        error = "".join(traceback.format_exception_only(type(exc), exc)).strip()[-2000:]
    failed = judged["failed"]
    metrics = judged["metrics"]
    fault = run.fault
    return {
        "run_id": run.run_id, "campaign": campaign, "app": run.app, "params": run.params_text,
        "fault_kind": fault.kind if fault else "none", "fault_onset_s": fault.onset_s if fault else math.nan,
        "fault_duration_s": fault.duration_s if fault else math.nan,
        "fault_magnitude": fault.magnitude if fault else math.nan, "seed": run.seed, "duration_s": _num(run.duration_s if run.duration_s is not None else metrics.get("simulated_s")),
        "verdict": failed[0] if failed else "pass", "failed_criteria": ",".join(failed),
        "error_metric": str(metrics.get("error_metric", "")), "error_value": _num(metrics.get("error_value")),
        "error_bound": _num(metrics.get("error_bound")), "fell": bool(metrics.get("fell", False)),
        "flag_latency_s": _num(metrics.get("flag_latency_s")), "recovery_s": _num(metrics.get("recovery_s")),
        "valid_fraction": _num(metrics.get("valid_fraction")), "metrics": json.dumps(metrics, default=str),
        "error": error, "bundle": bundle, "bundle_sha256": bundle_sha256(bundle) if bundle else "",
        **_versions(), "host": platform.node(), "pid": os.getpid(),
        "wall_s": time.perf_counter() - started, "command": run.command(),
    }


def _num(value: Any) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


def row_schema() -> Any:
    """The table's pyarrow schema (one per campaign, every part file the same)."""
    import pyarrow as pa

    text, f64 = pa.string(), pa.float64()
    return pa.schema([
        ("run_id", text), ("campaign", text), ("app", text), ("params", text), ("fault_kind", text),
        ("fault_onset_s", f64), ("fault_duration_s", f64), ("fault_magnitude", f64), ("seed", pa.int64()),
        ("duration_s", f64), ("verdict", text), ("failed_criteria", text), ("error_metric", text),
        ("error_value", f64), ("error_bound", f64), ("fell", pa.bool_()), ("flag_latency_s", f64),
        ("recovery_s", f64), ("valid_fraction", f64), ("metrics", text), ("error", text), ("bundle", text),
        ("bundle_sha256", text), ("edge_version", text), ("numpy_version", text), ("python_version", text),
        ("host", text), ("pid", pa.int64()), ("wall_s", f64), ("command", text),
    ])
