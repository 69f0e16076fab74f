"""Training data from recordings: a vehicle's logged CAN traffic decoded through the mapping, per cycle.

:func:`log_signals` reads each log (an ``edge record`` / ``--record`` directory, which carries its
mapping and DBC, or any CAN log ``can.LogReader`` reads with a mapping given) and feeds its frames,
cycle by cycle at the recipe's rate, through the device's own :class:`~edge.drivers.can_source.CanSource`
on a replay clock: the features and targets are the values the app would have seen, in the mapping's
units, with its stale rule. Cycles where a named signal is stale or not finite are dropped and cut
the log into runs (a running window must not span a gap); long runs are cut into ``segment_s`` pieces
so a recipe can hold some out for validation. ``stretch`` numbers the gap-free stretches themselves
(a stretch holds one or more runs): a recipe whose features carry state across cycles (the traction
detector's differences, the hybrid's physical models) computes them over a stretch, as the device
runs them from one gap to the next, and cuts windows and splits by run. Every vehicle recipe's
``--from-log`` comes through here.

Example::

    data = log_signals(["rec/"], ("ax_mps2", "vx_mps", "roll_rad"), rate_hz=50.0)
    data["ax_mps2"], data["run"], data["stretch"], data["t_s"]
"""

from __future__ import annotations

import os
import tempfile
from typing import Any, Sequence

import numpy as np

from edge.errors import EdgeValueError


def log_signals(paths: Sequence[str | os.PathLike], names: Sequence[str], *, rate_hz: float, mapping: Any = None,
                dbc: str | None = None, segment_s: float = 5.0, stale_periods: float = 2.5) -> dict[str, np.ndarray]:
    """Each of ``names`` (mapping features or targets) per good cycle of every log, float64, plus
    ``run`` (int: a new id per log, per gap and per ``segment_s``), ``stretch`` (int: a new id per log
    and per gap) and ``t_s`` (the log's clock)."""
    from edge.drivers.can_source import CanSource
    from edge.record.reading import cycles_at_rate, open_log
    from edge.record.replay import ReplayBus, ReplayClock, recorded_mapping

    columns: dict[str, list] = {n: [] for n in (*names, "run", "stretch", "t_s")}
    run = stretch = -1
    for path in paths:
        rec = open_log(path)
        with tempfile.TemporaryDirectory(prefix="edge-from-log-") as workdir:
            log_mapping, db = recorded_mapping(rec, mapping, dbc, workdir)
        missing = [n for n in names if n not in log_mapping.features and n not in log_mapping.targets]
        if missing:
            raise EdgeValueError(f"{path}: the mapping names no feature or target {missing}; it has features "
                                 f"{list(log_mapping.features)} and targets {list(log_mapping.targets)}. Add them to "
                                 "the mapping (a target is a measured signal, e.g. a test vehicle's reference sensor)")
        clock, bus = ReplayClock(), ReplayBus()
        source = CanSource(bus, db, log_mapping, clock=clock, stale_after_s=stale_periods / rate_hz)
        in_run, run_start = False, 0.0
        for cycle in cycles_at_rate(rec.frames, rate_hz):
            clock.t_s = cycle.t_s
            bus.load(cycle.frames)
            source.poll()
            values = [source.value(n) for n in names]
            good = all(not v.stale and np.isfinite(v.value) for v in values)
            if good and not in_run:
                stretch += 1
            if good and (not in_run or cycle.t_s - run_start >= segment_s):
                run, run_start = run + 1, cycle.t_s
            in_run = good
            if good:
                for n, v in zip(names, values, strict=True):
                    columns[n].append(v.value)
                columns["run"].append(run)
                columns["stretch"].append(stretch)
                columns["t_s"].append(cycle.t_s)
    if not columns["t_s"]:
        raise EdgeValueError(f"no cycle of {[os.fspath(p) for p in paths]} has every signal of {list(names)} fresh; "
                             "check the mapping against the log (`edge can check`)")
    return {k: np.asarray(v, dtype=np.int64 if k in ("run", "stretch") else np.float64) for k, v in columns.items()}
